"""Stage configs: layering, casting, validation, hashing."""

from __future__ import annotations

from pathlib import Path

import pytest

from pandora_data import manifest
from pandora_data.config import (
    build_config,
    check_options,
    config_params,
    flatten_options,
    parse_assignments,
    stage_config,
)
from pandora_data.errors import PandoraError


@stage_config("cfgtest")
class _Cfg:
    depth_m: float = 0.01
    passes: int = 4
    lookahead: bool = True
    weights: Path | None = None

    def validate(self) -> None:
        if self.depth_m <= 0:
            raise ValueError("depth_m must be > 0 (m)")


def test_defaults_then_layers_later_wins_and_strings_are_cast():
    cfg = build_config(_Cfg, {"cfgtest.passes": 2, "cfgtest.depth_m": 0.02},
                       {"cfgtest.passes": "7", "cfgtest.lookahead": "off", "other.x": 1})
    assert (cfg.depth_m, cfg.passes, cfg.lookahead, cfg.weights) == (0.02, 7, False, None)
    assert build_config(_Cfg, {"cfgtest.weights": "w/dir"}).weights == Path("w/dir")


@pytest.mark.parametrize("key,value,needle", [
    ("cfgtest.pases", 1, "unknown option 'cfgtest.pases'"),
    ("cfgtest.passes", "two", "must be an integer"),
    ("cfgtest.passes", True, "must be an integer"),
    ("cfgtest.depth_m", "nan", "finite"),
    ("cfgtest.depth_m", float("inf"), "finite"),
    ("cfgtest.lookahead", "maybe", "true or false"),
    ("cfgtest.depth_m", -1.0, "depth_m must be > 0"),
])
def test_bad_values_are_user_errors_naming_the_option(key, value, needle):
    with pytest.raises(PandoraError, match=needle):
        build_config(_Cfg, {key: value}, where=["here"])


def test_params_are_json_ready_and_change_with_values():
    a = config_params(build_config(_Cfg))
    b = config_params(build_config(_Cfg, {"cfgtest.weights": "x"}))
    assert a["weights"] is None and b["weights"] == "x" and a != b


def test_assignments_and_flattening():
    assert parse_assignments(["cfgtest.passes=3", "a.b = c "]) == {"cfgtest.passes": "3", "a.b": "c"}
    with pytest.raises(PandoraError, match="stage.field=value"):
        parse_assignments(["passes"])
    assert flatten_options({"cfgtest": {"passes": 1}, "cfgtest.depth_m": 0.1}) == {
        "cfgtest.passes": 1, "cfgtest.depth_m": 0.1}
    with pytest.raises(PandoraError, match="stage.field"):
        check_options({"passes": 1})
    with pytest.raises(PandoraError, match="unknown option prefix 'nosuchstage'"):
        check_options({"nosuchstage.x": 1})
    check_options({"ray.address": "auto", "cfgtest.passes": 2})


def test_manifest_song_options_are_validated_at_load(tmp_path):
    midi = tmp_path / "a.mid"
    midi.write_bytes(b"MThd")
    m = tmp_path / "m.toml"
    m.write_text('[[songs]]\nid = "a"\nmidi = "a.mid"\n[songs.options.cfgtest]\npasses = 2\n')
    (song,) = manifest.load(m)
    assert song.options == {"cfgtest.passes": 2}
    m.write_text('[[songs]]\nid = "a"\nmidi = "a.mid"\n[songs.options.cfgtest]\npasses = "x"\n')
    with pytest.raises(PandoraError, match=r"m.toml: song 'a', field 'options'"):
        manifest.load(m)


def test_manifest_defaults_options_apply_to_every_song_and_songs_win(tmp_path):
    (tmp_path / "a.mid").write_bytes(b"MThd")
    m = tmp_path / "m.toml"
    songs = ('[[songs]]\nid = "a"\nmidi = "a.mid"\n[songs.options.cfgtest]\npasses = 2\n'
             '[[songs]]\nid = "b"\nmidi = "a.mid"\n')
    m.write_text('[defaults.options.cfgtest]\npasses = 9\nlookahead = false\n' + songs)
    a, b = manifest.load(m)
    assert a.options == {"cfgtest.passes": 2, "cfgtest.lookahead": False}
    assert b.options == {"cfgtest.passes": 9, "cfgtest.lookahead": False}
    m.write_text('[defaults.options.cfgtest]\npasses = "x"\n' + songs)
    with pytest.raises(PandoraError, match=r"passes.*m.toml: \[defaults.options\]"):
        manifest.load(m)
    m.write_text('[defaults]\ntranspose = 1\n' + songs)  # [defaults] holds options only
    with pytest.raises(PandoraError, match=r"field 'defaults.transpose'"):
        manifest.load(m)


def test_the_corpus_manifest_gives_every_song_the_corpus_retarget_options(tmp_path):
    from pandora_data.music.corpus import CORPUS_RETARGET_OPTIONS, collection, manifest_text

    m = tmp_path / "bach.toml"
    m.write_text(manifest_text(collection("bach-chorales", limit=2), "two chorales"))
    want = {f"retarget.{k}": v for k, v in CORPUS_RETARGET_OPTIONS.items()}
    assert [s.options for s in manifest.load(m)] == [want, want]


def test_a_stage_whose_dependency_is_missing_is_not_an_unknown_prefix(monkeypatch):
    """An ImportError inside a stage module is a broken install: raised, not 'unknown option'."""
    import importlib

    from pandora_data import config as config_mod

    real = importlib.import_module

    def fake(name, *a, **k):
        if name == "pandora_data.stages.nosuchstage":
            raise ModuleNotFoundError(f"No module named {name!r}", name=name)
        if name == "pandora_data.stages.brokenstage":
            raise ModuleNotFoundError("No module named 'somedep'", name="somedep")
        return real(name, *a, **k)

    monkeypatch.setattr(config_mod.importlib, "import_module", fake)
    with pytest.raises(PandoraError, match="unknown option prefix 'nosuchstage'"):
        config_mod.config_class("nosuchstage")
    with pytest.raises(ModuleNotFoundError, match="somedep"):
        config_mod.config_class("brokenstage")


def test_a_toml_bool_for_a_string_option_is_its_toml_spelling():
    from pandora_data.config import config_class

    align = config_class("align")
    cfg = build_config(align, {"align.fix_octaves": True})
    assert cfg.fix_octaves == "true" and cfg.fix_mode == "true"
    assert build_config(align, {"align.fix_octaves": False}).fix_octaves == "false"
    with pytest.raises(PandoraError, match="fix_octaves"):
        build_config(align, {"align.fix_octaves": 3})
