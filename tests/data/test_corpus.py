"""music21 corpus songs: collections, the two-hand MIDI of a chorale, the scheme and the verb."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pretty_midi
import pytest
from typer.testing import CliRunner

from cli.data import app
from pandora_data import manifest
from pandora_data.errors import PandoraError
from pandora_data.music import corpus
from pandora_data.music.midi import load_midi
from pandora_data.piano import HIGHEST_PITCH, LOWEST_PITCH
from pandora_data.sources import fetch_midi

_CHORALE = "music21:bach/bwv66.6"
_CHORALE_QL = 36.0  # crotchets written in bwv66.6
_CHORALE_FERMATAS = 6


def test_bach_chorales_collection() -> None:
    pieces = corpus.collection("bach-chorales")
    assert len(pieces) >= 300  # music21's 371 Riemenschneider chorales, one per encoding
    ids = [p.id for p in pieces]
    assert len(set(ids)) == len(ids) and all(manifest._ID_RE.match(i) for i in ids)
    assert corpus.song_id("bach/bwv66.6") == "bach-bwv66-6"
    assert [p.id for p in corpus.collection("bach-chorales", limit=3)] == ids[:3]
    with pytest.raises(PandoraError, match="unknown corpus collection"):
        corpus.collection("nope")


def test_chorale_notes_hands_tempo_and_fermatas() -> None:
    notes, info = corpus.piece_notes(_CHORALE)
    assert info["hands"] == {"right": ["Soprano", "Alto"], "left": ["Tenor", "Bass"]}
    assert info["fermatas"] == _CHORALE_FERMATAS
    # Every fermata holds one crotchet more; at 72 crotchets per minute.
    want = (_CHORALE_QL + _CHORALE_FERMATAS * corpus.FERMATA_HOLD_QL) * 60 / corpus.DEFAULT_TEMPO_QPM
    assert info["duration_s"] == pytest.approx(want)
    pitch, on, off, hand = notes.T
    assert ((pitch >= LOWEST_PITCH) & (pitch <= HIGHEST_PITCH)).all()
    # The right hand (soprano + alto) plays above the left hand (tenor + bass) on average.
    assert pitch[hand == 0].mean() > pitch[hand == 1].mean() + 7
    # One key per pitch: a note of a pitch ends a control step before the next one starts.
    for p in np.unique(pitch):
        o, f = on[pitch == p], off[pitch == p]
        assert (f[:-1] <= o[1:] - corpus.REPEAT_GAP_S + 1e-9).all()
        assert (f - o >= corpus.MIN_NOTE_S - 1e-9).all()


def test_music21_scheme_fetches_a_two_hand_midi(tmp_path: Path) -> None:
    m = tmp_path / "m.toml"
    m.write_text(f'[[songs]]\nid = "c"\nmidi = "{_CHORALE}"\n')
    (song,) = manifest.load(m)
    assert song.midi == _CHORALE and song.midi_only
    rep = fetch_midi(song.midi, tmp_path / "song.mid", 1.0, 0)
    assert rep["corpus"]["tempo_qpm"] == corpus.DEFAULT_TEMPO_QPM
    pm = pretty_midi.PrettyMIDI(str(tmp_path / "song.mid"))
    assert [i.name.split()[0] for i in pm.instruments] == ["right", "left"]
    ms = load_midi(tmp_path / "song.mid")
    assert ms.n_notes == rep["corpus"]["notes"]
    with pytest.raises(PandoraError, match="no such work"):
        fetch_midi("music21:bach/bwv0.0", tmp_path / "x.mid", 1.0, 0)


def test_corpus_verb_writes_a_manifest(tmp_path: Path) -> None:
    out = tmp_path / "bach.toml"
    res = CliRunner().invoke(app, ["corpus", "bach-chorales", "--out", str(out), "--limit", "4"])
    assert res.exit_code == 0, res.output
    songs = manifest.load(out)
    assert len(songs) == 4 and all(s.midi.startswith(corpus.MUSIC21_SCHEME) for s in songs)
    assert all("public domain" in s.license and "music21" in s.source for s in songs)
    res = CliRunner().invoke(app, ["corpus", "nope", "--out", str(out)])
    assert res.exit_code != 0 and "unknown corpus collection" in res.output


def test_piano_collection_maps_staves_to_hands() -> None:
    pieces = corpus.collection("piano")
    assert [p.path for p in pieces] == list(corpus.PIANO_PIECES)
    notes, info = corpus.piece_notes("music21:schoenberg/opus19/movement6")
    assert set(info["hands"]) == {"right", "left"} and info["notes"] == len(notes) > 0
    assert notes[notes[:, 3] == 0, 0].mean() > notes[notes[:, 3] == 1, 0].mean()
