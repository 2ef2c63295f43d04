"""Bad inputs and faults as a hostile new user meets them (issue 15), through the real console
scripts (`.venv/bin/pandora-data`, `.venv/bin/pandora`, run as subprocesses with this tree first on
PYTHONPATH).

Every case asserts: the exit code (2 user error, 1 failed work, 0 with the named warning), exactly
one message line (``error: ...`` or ``FAILED ...``) that names the input and the fix, no Python
traceback, and no output left that looks finished. The cases run two at a time in a thread pool
(each is a process), so the module costs about half the sum of its process start-ups.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pretty_midi
import pytest

REPO = Path(__file__).resolve().parents[2]
BIN = Path(sys.executable).parent
sys.path.insert(0, str(REPO / "tests" / "policy"))
from policy_fixtures import write_synthetic_shards  # noqa: E402

_PARALLEL = 2  # the development machine's cores
_TIMEOUT_S = 240
_PITCHES = (60, 64, 67, 65, 62)


def script_env() -> dict[str, str]:
    """The environment of a console-script run: this tree's code, wide lines, quiet libraries."""
    return dict(os.environ, PYTHONPATH=str(REPO), OPENBLAS_NUM_THREADS="1", MUJOCO_GL="egl",
                PYTHONWARNINGS="ignore", COLUMNS="400", NO_COLOR="1")


def run_script(script: str, *args: str | Path, cwd: Path | None = None,
               timeout: float = _TIMEOUT_S) -> subprocess.CompletedProcess:
    return subprocess.run([str(BIN / script), *map(str, args)], capture_output=True, text=True,
                          env=script_env(), cwd=cwd, timeout=timeout)


def message_lines(p: subprocess.CompletedProcess) -> list[str]:
    """The error lines of a run (``error:`` / ``FAILED`` / validate's ``invalid``)."""
    text = p.stderr + p.stdout
    return [ln.strip() for ln in text.splitlines()
            if ln.strip().startswith(("error:", "FAILED", "invalid"))]


def write_midi(path: Path, n: int = len(_PITCHES), step_s: float = 0.4) -> Path:
    pm = pretty_midi.PrettyMIDI()
    inst = pretty_midi.Instrument(program=0)
    for i in range(n):
        t = i * step_s
        inst.notes.append(pretty_midi.Note(80, _PITCHES[i % len(_PITCHES)], t, t + 0.8 * step_s))
    pm.instruments.append(inst)
    pm.write(str(path))
    return path


def write_video(path: Path, n: int, faststart: bool = True, size: tuple[int, int] = (64, 48),
                fps: int = 25) -> Path:
    """A small noise video; ``faststart`` puts the index first, as web downloads have it (so a
    cut file still opens and must be caught by its length)."""
    import av

    rng = np.random.default_rng(0)
    opts = {"movflags": "faststart"} if faststart else {}
    with av.open(str(path), "w", options=opts) as c:
        s = c.add_stream("mpeg4", rate=fps)
        s.width, s.height, s.pix_fmt = size[0], size[1], "yuv420p"
        for _ in range(n):
            img = rng.integers(0, 256, (size[1], size[0], 3), dtype=np.uint8)
            for pk in s.encode(av.VideoFrame.from_ndarray(img, format="rgb24")):
                c.mux(pk)
        for pk in s.encode():
            c.mux(pk)
    return path


@dataclass
class Inputs:
    """Every input of the cases, made once per module under ``root``."""

    root: Path
    midi: Path
    long_midi: Path
    video: Path
    half_video: Path
    shards: Path
    files: dict[str, Path] = field(default_factory=dict)

    def manifest(self, name: str, body: str) -> Path:
        p = self.root / "manifests" / name
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(body)
        return p

    def song(self, name: str, extra: str = "", midi: bool = True, video: bool = False) -> Path:
        lines = ['[[songs]]', 'id = "s"']
        if midi:
            lines.append(f'midi = "{self.midi}"')
        if video:
            lines.append(f'video = "{self.video}"')
        return self.manifest(name, "\n".join(lines) + "\n" + extra)

    def work(self, name: str) -> Path:
        return self.root / "work" / name


def _damaged_shards(src: Path, root: Path) -> dict[str, Path]:
    out = {}
    data = sorted(src.rglob("data/**/*.parquet"))[0].relative_to(src)

    def copy(name: str) -> Path:
        d = root / name
        shutil.copytree(src, d)
        out[name] = d
        return d

    raw = (src / data).read_bytes()
    d = copy("flipped")
    b = bytearray(raw)
    mid = len(b) // 2
    b[mid:mid + 64] = bytes(x ^ 0xFF for x in b[mid:mid + 64])
    (d / data).write_bytes(bytes(b))
    copy("truncated")
    (root / "truncated" / data).write_bytes(raw[: len(raw) // 2])
    copy("missing")
    (root / "missing" / data).unlink()
    copy("notjson")
    (root / "notjson" / "meta" / "info.json").write_text('{"codebase_version": "v3.0", ')
    return out


@pytest.fixture(scope="module")
def inputs(tmp_path_factory) -> Inputs:
    root = tmp_path_factory.mktemp("bad-inputs")
    full = write_video(root / "full.mp4", 100)
    half = root / "half.mp4"
    half.write_bytes(full.read_bytes()[: full.stat().st_size // 2])
    long_midi = write_midi(root / "long.mid", n=800, step_s=2.0)  # 27 min against a 2 s video
    inp = Inputs(root=root, midi=write_midi(root / "s.mid"), long_midi=long_midi,
                 video=write_video(root / "clip.mp4", 50), half_video=half,
                 shards=write_synthetic_shards(root / "shards", 2, 12))
    inp.files.update(_damaged_shards(inp.shards, root / "damaged"))
    (root / "not-midi.mid").write_text("this is not a MIDI file\n")
    (root / "empty.mp4").write_bytes(b"")
    (root / "text.mp4").write_text("no video here\n")
    (root / "a-file").write_text("x")
    (root / "full-dir").mkdir()
    (root / "full-dir" / "something.txt").write_text("x")
    return inp


@pytest.fixture(scope="module")
def run_dir(inputs: Inputs) -> Path:
    """One tiny trained checkpoint (1 optimiser step), for the damaged-checkpoint cases."""
    out = inputs.root / "runs" / "tiny"
    p = run_script("pandora", "train", "--dataset", inputs.shards, "--out", out, "--epochs", "1",
                   "--batch-size", "8", "--down-dims", "16,32", "--max-steps", "1", "--threads",
                   "1", "--val-fraction", "0", "--no-progress")
    assert p.returncode == 0, p.stderr
    return out


def _damaged_run(src: Path, name: str, damage: Callable[[Path], None]) -> Path:
    d = src.parent / name
    if not d.exists():
        shutil.copytree(src, d)
        damage(d)
    return d


def _cut(path: Path) -> None:
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])


def _drop_key(path: Path) -> None:
    doc = json.loads(path.read_text())
    doc.pop("features")
    path.write_text(json.dumps(doc))


# -- the cases --------------------------------------------------------------------------------
@dataclass(frozen=True)
class Case:
    """One bad input: the command, and what the user must see.

    Attributes:
        id: test id.
        script: "pandora-data" or "pandora".
        args: the arguments, from the inputs (and the trained run dir for ``needs_run``).
        rc: expected exit code.
        says: substrings of the one message line (the input named, the fix).
        absent: paths that must not exist afterwards (nothing that looks finished).
        before: arguments of an earlier run of the same script (e.g. fetch before align --only).
        warning: rc 0 and this text somewhere in the output instead of an error line.
        needs_run: the case needs the trained checkpoint.
        listing: several message lines are right (validate lists every problem); ``says`` is
            then checked against the first.
    """

    id: str
    script: str
    args: Callable[..., list]
    rc: int
    says: tuple[str, ...] = ()
    absent: Callable[..., list] = lambda i: []
    before: Callable[..., list] | None = None
    warning: str = ""
    needs_run: bool = False
    listing: bool = False


D, P = "pandora-data", "pandora"


def _w(i: Inputs, name: str) -> list:
    return ["-w", i.work(name)]


CASES: list[Case] = [
    # 3. silent wrong data in the manifest
    Case("offset-nan", D, lambda i: ["fetch", i.song("nan.toml", "offset_s = nan\n"),
                                     *_w(i, "nan")], 2, ("nan.toml", "offset_s", "finite"),
         lambda i: [i.work("nan")]),
    Case("offset-inf", D, lambda i: ["fetch", i.song("inf.toml", "offset_s = -inf\n"),
                                     *_w(i, "inf")], 2, ("offset_s", "finite")),
    Case("offset-string", D, lambda i: ["fetch", i.song("ostr.toml", 'offset_s = "2 s"\n'),
                                        *_w(i, "ostr")], 2, ("offset_s", "number of seconds")),
    Case("offset-absurd", D, lambda i: ["fetch", i.song("obig.toml", "offset_s = 1e6\n"),
                                        *_w(i, "obig")], 2, ("offset_s", "absurd")),
    # 4. messages that keep their brackets
    Case("empty-manifest", D, lambda i: ["fetch", i.manifest("empty.toml", ""), *_w(i, "em")],
         2, ("empty.toml", "[[songs]]", "add at least one")),
    Case("bracketed-path", D, lambda i: ["fetch", i.manifest(
        "we[ir]d [songs].toml", '[[songs]]\nid = "s"\nmidi = "gone.mid"\n'), *_w(i, "br")], 2,
        ("we[ir]d [songs].toml", "field 'midi'", "file not found")),
    Case("keyboard-corners", D, lambda i: ["fetch", i.song(
        "kbc.toml", "[songs.keyboard]\ncorners = [[1, 2], [3]]\nlowest_pitch = 21\n",
        video=True), *_w(i, "kbc")], 2, ("keyboard.corners", "[u, v]", "corners = [[")),
    Case("keyboard-corners-nan", D, lambda i: ["fetch", i.song(
        "kbn.toml", "[songs.keyboard]\ncorners = [[nan, 2], [3, 4], [5, 6], [7, 8]]\n"
        "lowest_pitch = 21\n", video=True), *_w(i, "kbn")], 2, ("keyboard.corners", "finite")),
    Case("keyboard-pitch", D, lambda i: ["fetch", i.song(
        "kbp.toml", "[songs.keyboard]\ncorners = [[0, 9], [9, 9], [9, 0], [0, 0]]\n"
        "lowest_pitch = 5\n", video=True), *_w(i, "kbp")], 2,
        ("keyboard.lowest_pitch", "21..108")),
    # manifest structure
    Case("bad-toml", D, lambda i: ["fetch", i.manifest("bad.toml", "[[songs]\nid = 's'\n"),
                                   *_w(i, "bt")], 2, ("bad.toml", "not valid TOML")),
    Case("unknown-field", D, lambda i: ["fetch", i.song("typo.toml", f'vidoe = "{i.video}"\n'),
                                        *_w(i, "uf")], 2, ("field 'vidoe'", "allowed")),
    Case("duplicate-id", D, lambda i: ["fetch", i.manifest(
        "dup.toml", f'[[songs]]\nid = "a"\nmidi = "{i.midi}"\n[[songs]]\nid = "a"\n'
        f'midi = "{i.midi}"\n'), *_w(i, "dup")], 2, ("duplicate id", "unique")),
    Case("bad-id", D, lambda i: ["fetch", i.manifest(
        "badid.toml", f'[[songs]]\nid = "My Song"\nmidi = "{i.midi}"\n'), *_w(i, "bid")], 2,
        ("field 'id'", "lowercase")),
    Case("no-midi-no-video", D, lambda i: ["fetch", i.manifest(
        "nothing.toml", '[[songs]]\nid = "a"\n'), *_w(i, "nn")], 2,
        ("field 'midi'", "video-only")),
    Case("transpose", D, lambda i: ["fetch", i.song("tr.toml", "transpose = 9\n"),
                                    *_w(i, "tr")], 2, ("transpose", "-3..3")),
    # targets and options
    Case("unknown-song", D, lambda i: ["fetch", i.song("one.toml"), *_w(i, "us"), "--song",
                                       "nope"], 2, ("no song 'nope'", "songs are: s")),
    Case("target-missing", D, lambda i: ["track", i.root / "nothing.mp4", *_w(i, "tm")], 2,
         ("nothing.mp4", "file not found")),
    Case("target-folder", D, lambda i: ["fetch", i.root / "full-dir", *_w(i, "tf")], 2,
         ("full-dir", "is a folder", ".toml")),
    Case("midi-twice", D, lambda i: ["fetch", i.midi, "--midi", i.midi, *_w(i, "mt")], 2,
         ("--midi", "already a MIDI file")),
    Case("midi-option-missing", D, lambda i: ["fetch", i.video, "--midi", i.root / "no.mid",
                                              *_w(i, "mom")], 2, ("--midi", "not found")),
    Case("midi-for-manifest", D, lambda i: ["fetch", i.song("m4m.toml"), "--midi", i.midi,
                                            *_w(i, "m4m")], 2, ("--midi", "manifest")),
    Case("executor", D, lambda i: ["fetch", i.song("ex.toml"), *_w(i, "ex"), "--executor",
                                   "slurm"], 2, ("executor 'slurm'", "local")),
    # usage errors: one line naming the option and --help, not a boxed panel
    Case("jobs-zero", D, lambda i: ["fetch", i.song("j0.toml"), *_w(i, "j0"), "--jobs", "0"],
         2, ("'--jobs'", "greater than or equal to 1", "`pandora-data fetch --help`"),
         lambda i: [i.work("j0")]),
    Case("unknown-option", D, lambda i: ["fetch", i.song("uo.toml"), "--max-hieght", "5"], 2,
         ("No such option: --max-hieght", "--help")),
    Case("missing-argument", D, lambda i: ["build", "--out", i.root / "ma"], 2,
         ("Missing argument 'target'", "`pandora-data build --help`")),
    Case("unknown-verb", D, lambda i: ["trak", i.song("uv.toml")], 2,
         ("No such command 'trak'", "`pandora-data --help`")),
    Case("train-epochs-text", P, lambda i: ["train", "--dataset", i.shards, "--out",
                                            i.root / "runs" / "et", "--epochs", "ten"], 2,
         ("'--epochs'", "valid integer", "`pandora train --help`"),
         lambda i: [i.root / "runs" / "et"]),
    Case("validate-not-a-dataset", D, lambda i: ["validate", i.root / "full-dir"], 2,
         ("full-dir", "not a shards folder")),
    # 1./2. output locations, checked before any work
    Case("workdir-under-file", D, lambda i: ["fetch", i.song("w1.toml"), "-w",
                                             "/etc/passwd/x"], 2,
         ("-w /etc/passwd/x", "is a file", "choose another -w")),
    Case("workdir-is-file", D, lambda i: ["fetch", i.song("w2.toml"), "-w", i.root / "a-file"],
         2, ("-w", "a-file", "is a file")),
    Case("build-out-under-file", D, lambda i: ["build", i.song("b1.toml"), *_w(i, "b1"),
                                               "--out", "/etc/passwd/shards"], 2,
         ("--out /etc/passwd/shards", "choose another --out"), lambda i: [i.work("b1")]),
    Case("build-out-not-shards", D, lambda i: ["build", i.song("b2.toml"), *_w(i, "b2"),
                                               "--out", i.root / "full-dir"], 2,
         ("--out", "not a shard dataset"), lambda i: [i.work("b2")]),
    Case("view-save-under-file", D, lambda i: ["view", i.song("v1.toml"), "--song", "s",
                                               *_w(i, "v1"), "--save", "/etc/passwd/x.rrd"], 2,
         ("--save /etc/passwd/x.rrd", "choose another --save")),
    Case("view-save-folder", D, lambda i: ["view", i.song("v2.toml"), "--song", "s",
                                           *_w(i, "v2"), "--save", i.root / "full-dir"], 2,
         ("--save", "is a folder")),
    Case("view-nowhere", D, lambda i: ["view", i.song("v3.toml"), "--song", "s", *_w(i, "v3")],
         2, ("--save out.rrd", "--spawn")),
    # broken inputs found by a stage: that song fails (exit 1), nothing looks finished
    Case("not-a-midi", D, lambda i: ["fetch", i.root / "not-midi.mid", *_w(i, "nm")], 1,
         ("not-midi.mid", "not a MIDI file", ".mid"),
         lambda i: [i.work("nm") / "not-midi" / "source" / "song.mid",
                    i.work("nm") / "not-midi" / "reports" / "fetch.json"]),
    Case("video-truncated", D, lambda i: ["fetch", i.half_video, "--midi", i.midi,
                                          *_w(i, "vt")], 1,
         ("half.mp4", "truncated", "of its declared", "download it again"),
         lambda i: [i.work("vt") / "half" / "source" / "video.mp4",
                    i.work("vt") / "half" / "reports" / "fetch.json"]),
    Case("video-empty", D, lambda i: ["fetch", i.root / "empty.mp4", "--midi", i.midi,
                                      *_w(i, "ve")], 1, ("empty.mp4", "empty (0 bytes)"),
         lambda i: [i.work("ve") / "empty" / "reports" / "fetch.json"]),
    Case("video-not-video", D, lambda i: ["fetch", i.root / "text.mp4", "--midi", i.midi,
                                          *_w(i, "vn")], 1, ("text.mp4", "not a readable video"),
         lambda i: [i.work("vn") / "text" / "reports" / "fetch.json"]),
    Case("midi-far-longer", D, lambda i: ["align", "--only", i.video, "--midi", i.long_midi,
                                          *_w(i, "lm")], 1,
         ("MIDI spans", "video only", "give the MIDI of this video"),
         lambda i: [i.work("lm") / "clip" / "trajectory.parquet",
                    i.work("lm") / "clip" / "reports" / "align.json"],
         before=lambda i: ["fetch", i.video, "--midi", i.long_midi, *_w(i, "lm")]),
    Case("no-keyboard", D, lambda i: ["calibrate", "--only", i.song("kb.toml", video=True),
                                      *_w(i, "nk")], 1,
         ("no keyboard found", "keyboard = { corners = [[u, v], [u, v], [u, v], [u, v]], "
          "lowest_pitch = N }", "[[songs]]", "calibrate_failed.png"),
         lambda i: [i.work("nk") / "s" / "keyboard.json", i.work("nk") / "s" / "reports" /
                    "calibrate.json"],
         before=lambda i: ["fetch", i.song("kb.toml", video=True), *_w(i, "nk")]),
    # 8. a video without MIDI: video stages work, align says it needs the MIDI
    Case("video-only-fetch", D, lambda i: ["fetch", i.song("vo1.toml", midi=False, video=True),
                                           *_w(i, "vo1")], 0,
         warning="video-only song (no midi)"),
    Case("video-only-align", D, lambda i: ["align", i.song("vo2.toml", midi=False, video=True),
                                           *_w(i, "vo2")], 2,
         ("song 's' has no MIDI", "align and later stages need one", 'midi = "PATH_OR_URL"',
          "vo2.toml"), lambda i: [i.work("vo2")]),
    Case("video-only-build", D, lambda i: ["build", i.song("vo3.toml", midi=False, video=True),
                                           *_w(i, "vo3"), "--out", i.root / "vo3-shards"], 2,
         ("has no MIDI", "need one"), lambda i: [i.work("vo3"), i.root / "vo3-shards"]),
    Case("video-only-single", D, lambda i: ["align", i.video, *_w(i, "vo4")], 2,
         ("has no MIDI", "--midi PATH_OR_URL"), lambda i: [i.work("vo4")]),
    Case("video-only-mixed", D, lambda i: ["align", i.manifest(
        "vo5.toml", f'[[songs]]\nid = "v"\nvideo = "{i.video}"\n[[songs]]\nid = "m"\n'
        f'midi = "{i.midi}"\n'), *_w(i, "vo5")], 1, ("FAILED v", "has no MIDI", "need one"),
         lambda i: [i.work("vo5") / "v"]),
    # shard datasets: validate rejects, info refuses, nothing crashes
    Case("validate-flipped", D, lambda i: ["validate", i.files["flipped"]], 1,
         ("invalid", "file-000.parquet"), listing=True),
    Case("validate-missing-dir", D, lambda i: ["validate", i.root / "nope"], 2,
         ("nope", "no such folder", "pandora-data build")),
    Case("info-not-json", D, lambda i: ["info", i.files["notjson"]], 2,
         ("info.json", "not valid JSON", "rebuild")),
    Case("info-truncated", D, lambda i: ["info", i.files["truncated"]], 2,
         ("file-000.parquet", "truncated", "rebuild")),
    Case("info-missing-file", D, lambda i: ["info", i.files["missing"]], 2,
         ("file-000.parquet", "missing", "rebuild")),
    Case("info-not-a-dataset", D, lambda i: ["info", i.root / "full-dir"], 2,
         ("full-dir", "not a shards folder", "pandora-data build")),
    Case("validate-not-json", D, lambda i: ["validate", i.files["notjson"]], 1,
         ("invalid", "not valid JSON")),
    # `pandora`: the same exit codes
    Case("train-max-steps-0", P, lambda i: ["train", "--dataset", i.shards, "--out",
                                            i.root / "runs" / "ms0", "--max-steps", "0"], 2,
         ("--max-steps 0", ">= 1"), lambda i: [i.root / "runs" / "ms0"]),
    Case("train-target-scaling", P, lambda i: ["train", "--dataset", i.shards, "--out",
                                               i.root / "runs" / "ts", "--target-scaling",
                                               "zscore"], 2,
         ("--target-scaling zscore", "minmax or standard"), lambda i: [i.root / "runs" / "ts"]),
    Case("train-out-is-file", P, lambda i: ["train", "--dataset", i.shards, "--out",
                                            "/etc/passwd"], 2,
         ("--out /etc/passwd", "is a file")),
    Case("train-out-under-file", P, lambda i: ["train", "--dataset", i.shards, "--out",
                                               "/etc/passwd/run"], 2,
         ("--out /etc/passwd/run", "choose another --out")),
    Case("train-flipped-shards", P, lambda i: ["train", "--dataset", i.files["flipped"],
                                               "--out", i.root / "runs" / "fl"], 2,
         ("--dataset", "flipped", "validat"), lambda i: [i.root / "runs" / "fl"]),
    Case("train-truncated-shards", P, lambda i: ["train", "--dataset", i.files["truncated"],
                                                 "--out", i.root / "runs" / "tr"], 2,
         ("--dataset", "truncated", "rebuild"), lambda i: [i.root / "runs" / "tr"]),
    Case("train-no-dataset", P, lambda i: ["train", "--dataset", i.root / "none", "--out",
                                           i.root / "runs" / "nd"], 2,
         ("--dataset", "not a shard store", "pandora-data build")),
    Case("train-bracketed-path", P, lambda i: ["train", "--dataset", i.root / "sh[1] [x]",
                                               "--out", i.root / "runs" / "bp"], 2,
         ("sh[1] [x]", "not a shard store")),
    Case("train-lr-nan", P, lambda i: ["train", "--dataset", i.shards, "--out",
                                       i.root / "runs" / "lr", "--lr", "nan"], 2,
         ("--lr nan", "positive")),
    Case("train-val-fraction", P, lambda i: ["train", "--dataset", i.shards, "--out",
                                             i.root / "runs" / "vf", "--val-fraction", "1.5"], 2,
         ("--val-fraction 1.5", "[0, 1)")),
    Case("train-down-dims", P, lambda i: ["train", "--dataset", i.shards, "--out",
                                          i.root / "runs" / "dd", "--down-dims", "a,b"], 2,
         ("--down-dims 'a,b'", "comma-separated integers")),
    Case("eval-no-run", P, lambda i: ["eval", "--checkpoint", i.root / "runs" / "none",
                                      "--dataset", i.shards], 2,
         ("--checkpoint", "no such run dir", "pandora train")),
    Case("resume-truncated-state", P, lambda i, r: ["train", "--dataset", i.shards, "--out",
                                                    _damaged_run(r, "cut-state", lambda d: _cut(
                                                        d / "train_state.pt")), "--resume"], 2,
         ("train_state.pt", "unreadable training state", "without --resume"), needs_run=True),
    Case("eval-half-weights", P, lambda i, r: ["eval", "--checkpoint", _damaged_run(
        r, "cut-weights", lambda d: _cut(d / "model.safetensors")), "--dataset", i.shards], 2,
        ("model.safetensors", "unreadable weights", "retrain"),
        lambda i: [i.root / "runs" / "cut-weights" / "eval" / "eval.json"], needs_run=True),
    Case("eval-normalizer-keys", P, lambda i, r: ["eval", "--checkpoint", _damaged_run(
        r, "no-key", lambda d: _drop_key(d / "normalizer.json")), "--dataset", i.shards], 2,
        ("normalizer.json", "lacks key 'features'", "retrain"),
        lambda i: [i.root / "runs" / "no-key" / "eval" / "eval.json"], needs_run=True),
    Case("eval-config-not-json", P, lambda i, r: ["eval", "--checkpoint", _damaged_run(
        r, "bad-config", lambda d: (d / "config.json").write_text("{")), "--dataset", i.shards],
        2, ("config.json", "not valid JSON"), needs_run=True),
    Case("finetune-half-weights", P, lambda i, r: ["finetune", "--checkpoint", _damaged_run(
        r, "cut-weights-ft", lambda d: _cut(d / "model.safetensors")), "--dataset", i.shards,
        "--oracle", "none"], 2, ("model.safetensors", "unreadable weights"), needs_run=True),
]


TIMES: dict[str, float] = {}


def _run_case(case: Case, inp: Inputs, run: Path | None) -> subprocess.CompletedProcess:
    import time

    t0 = time.perf_counter()
    args = case.args(inp, run) if case.needs_run else case.args(inp)
    if case.before is not None:
        pre = run_script(case.script, *case.before(inp))
        assert pre.returncode == 0, f"{case.id}: the preparing run failed: {pre.stderr}"
    p = run_script(case.script, *args)
    TIMES[case.id] = time.perf_counter() - t0
    return p


@pytest.fixture(scope="module")
def results(inputs: Inputs, request) -> dict[str, subprocess.CompletedProcess]:
    """Runs every case once, :data:`_PARALLEL` at a time."""
    wanted = {c.id for c in CASES}
    run = request.getfixturevalue("run_dir") if any(c.needs_run for c in CASES) else None
    with ThreadPoolExecutor(_PARALLEL) as pool:
        futs = {c.id: pool.submit(_run_case, c, inputs, run) for c in CASES if c.id in wanted}
        out = {k: f.result() for k, f in futs.items()}
    if os.environ.get("PANDORA_CASE_TIMES"):
        print(json.dumps({k: round(v, 1) for k, v in sorted(TIMES.items(), key=lambda x: -x[1])}))
    return out


def test_enough_cases() -> None:
    assert len(CASES) >= 40 and len({c.id for c in CASES}) == len(CASES)


@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_bad_input(case: Case, inputs: Inputs, results: dict) -> None:
    p = results[case.id]
    out = p.stderr + p.stdout
    assert "Traceback" not in out, out
    assert p.returncode == case.rc, f"exit {p.returncode}, expected {case.rc}:\n{out}"
    lines = message_lines(p)
    if case.warning:
        assert not lines and case.warning in out, out
    else:
        assert len(lines) == 1 or (case.listing and lines), \
            f"expected one message line, got {lines}:\n{out}"
        for s in case.says:
            assert s in lines[0], f"{s!r} not in the message: {lines[0]}"
    for path in case.absent(inputs):
        assert not Path(path).exists(), f"{path} exists after a failed run"


@pytest.fixture
def tiny_disk(tmp_path: Path):
    """A 256 KiB tmpfs (needs root and mount rights; skips otherwise)."""
    d = tmp_path / "tiny"
    d.mkdir()
    p = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=256k", "tmpfs", str(d)],
                       capture_output=True, text=True)
    if p.returncode != 0:
        pytest.skip(f"cannot mount a small tmpfs here: {p.stderr.strip()}")
    try:
        yield d
    finally:
        subprocess.run(["umount", str(d)], capture_output=True)


def test_full_disk_is_found_before_any_work(inputs: Inputs, tiny_disk: Path) -> None:
    """Free space is checked before the first stage: a full disk is one line, nothing written."""
    out = tiny_disk / "shards"
    p = run_script("pandora-data", "build", inputs.song("disk.toml"), "-w", tiny_disk / "w",
                   "--out", out)
    assert p.returncode == 2 and "Traceback" not in p.stderr, p.stderr
    (line,) = message_lines(p)
    assert "-w" in line and "MiB free" in line and "free some space or choose another -w" in line
    assert not (tiny_disk / "w").exists() and not out.exists()
    p = run_script("pandora", "train", "--dataset", inputs.shards, "--out", tiny_disk / "run")
    assert p.returncode == 2 and "Traceback" not in p.stderr, p.stderr
    (line,) = message_lines(p)
    assert "--out" in line and "MiB free" in line and not (tiny_disk / "run").exists()
