"""Shard bytes do not depend on the executor or the work dir: in-process, --jobs 2, and Ray give
identical files."""

from __future__ import annotations

import hashlib
from pathlib import Path

import pretty_midi
import pytest

from pandora_data import runner, shards
from pandora_data.manifest import Song

_STAGES = ["fetch", "align", "retarget"]
_PITCHES = (60, 64, 67, 65, 62)
_NOTE_S = 0.4


def _midi(path: Path, transpose: int) -> Path:
    pm = pretty_midi.PrettyMIDI()
    inst = pretty_midi.Instrument(program=0)
    for i, p in enumerate(_PITCHES):
        inst.notes.append(pretty_midi.Note(80, p + transpose, i * _NOTE_S, (i + 0.8) * _NOTE_S))
    pm.instruments.append(inst)
    pm.write(str(path))
    return path


def _data_digests(root: Path) -> dict[str, str]:
    # Every file, meta/ included: the runs use different work dirs, and no shard file may
    # depend on where it was built.
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.mark.slow
def test_same_bytes_whichever_executor_ran_the_stages(tmp_path: Path) -> None:
    songs = [Song(id=f"s{i}", midi=str(_midi(tmp_path / f"s{i}.mid", 2 * i))) for i in range(2)]
    digests = []
    runs = [("local", 1), ("local", 2)]
    try:
        import ray  # noqa: F401

        runs.append(("ray", 1))
    except ImportError:
        pass
    for k, (executor, jobs) in enumerate(runs):
        work, out = tmp_path / f"w{k}", tmp_path / f"shards{k}"
        opts = {"ray.local_cpus": 2} if executor == "ray" else {}
        res = runner.run_songs(songs, work, _STAGES, options=opts, jobs=jobs, executor=executor,
                               show_progress=False)
        assert all(r.ok for r in res), [r.error for r in res]
        shards.build_from_workdir(songs, work, out)
        assert shards.validate(out) == []
        digests.append(_data_digests(out))
    assert digests[0] and all(d == digests[0] for d in digests[1:]), runs
