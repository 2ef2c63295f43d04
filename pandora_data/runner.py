"""Stage runner: stage order, skip-by-hash, per-song failure isolation.

A stage is a module in :mod:`pandora_data.stages` exposing ``STAGE = StageSpec(...)``. The runner
hashes the files and parameters a stage declares as inputs, and its code (the stage's ``VERSION``
and the code of its modules, docstrings and comments left out); when a song's report for that
stage records the same hashes and every declared output exists, the stage is skipped. Where the
songs run (this process, worker processes, Ray) is an executor's job
(:mod:`pandora_data.executors`). The report is written last, after all outputs have been renamed
into place, so it marks a finished stage.
"""

from __future__ import annotations

import ast
import contextlib
import fcntl
import importlib
import importlib.metadata
import importlib.util
import json
import os
import platform
import sys
import time
import traceback
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from functools import cache
from pathlib import Path
from typing import Any, TypeVar

from pandora_data import interrupts
from pandora_data.config import build_config
from pandora_data.errors import Interrupted, PandoraError, SongBusy
from pandora_data.executors import Executor, LocalExecutor, SongResult
from pandora_data.manifest import Song
from pandora_data.stages import STAGE_ORDER
from pandora_data.workdir import SongDir, clean_temporaries, file_hash, text_hash, write_json

_VERSION_PACKAGES = ("pandora", "numpy", "mediapipe", "mujoco", "mink", "robopianist", "pretty_midi",
                     "librosa", "pyarrow", "av", "yt-dlp", "torch")
REPORT_VERSION = 1
MIDI_STAGES: tuple[str, ...] = ("align", "retarget")  # stages that need the song's MIDI
_C = TypeVar("_C")
LOCK_NAME = ".lock"  # per song work dir; flock'ed while a process runs stages for the song
_LOCK_POLL_S = 0.5  # how often a run waiting for a song's lock (option lock.wait_s) retries


ProgressFn = Callable[[str, int | None, int], None]  # (description, total or None, advance)


@dataclass
class StageContext:
    """What a stage gets to work with.

    Attributes:
        song: the manifest record.
        wd: the song's work-dir paths.
        options: stage options from the CLI/config, e.g. ``{"fetch.max_height": 720}``.
        log: prints one line to the user (through the progress console).
        progress: ``progress(description, total, advance)`` drives the frames bar.
    """

    song: Song
    wd: SongDir
    options: dict[str, Any] = field(default_factory=dict)
    log: Callable[[str], None] = print
    progress: ProgressFn = lambda desc, total, adv: None

    def config(self, cls: type[_C]) -> _C:
        """The stage config ``cls`` (:mod:`pandora_data.config`): its defaults, overridden by the
        song's ``[songs.options]`` in the manifest, overridden by this run's options."""
        return build_config(cls, self.song.options, self.options,
                            where=[f"manifest {self.song.manifest}, song {self.song.id!r}",
                                   "command line"])


@dataclass(frozen=True)
class StageSpec:
    """A stage's contract with the runner.

    Attributes:
        name: stage name, one of :data:`STAGE_ORDER`.
        run: does the work; writes outputs atomically; returns report fields (counts, quality...).
        inputs: named input files (hashed by content) of a song.
        params: named parameters that change the output (hashed with the inputs).
        outputs: files that must exist for the stage to count as finished.
        applies: False where the stage has nothing to do for a song (e.g. track on MIDI-only).
        version: the stage's ``VERSION``, bumped by hand when its output changes for the same
            inputs and params; part of the skip-by-hash key.
        code: modules whose source is the stage's algorithm (the stage module is always
            included); their content hash is part of the key too, so an upgrade reruns the stage.
    """

    name: str
    run: Callable[[StageContext], dict[str, Any]]
    inputs: Callable[[StageContext], dict[str, Path | None]]
    outputs: Callable[[StageContext], list[Path]]
    params: Callable[[StageContext], dict[str, Any]] = lambda ctx: {}
    applies: Callable[[Song], bool] = lambda song: True
    version: int = 1
    code: tuple[str, ...] = ()


def load_stage(name: str) -> StageSpec:
    if name not in STAGE_ORDER:
        raise PandoraError(f"unknown stage {name!r}; stages are: {', '.join(STAGE_ORDER)}")
    mod = importlib.import_module(f"pandora_data.stages.{name}")
    return mod.STAGE


def package_versions() -> dict[str, str]:
    out = {"python": platform.python_version()}
    for p in _VERSION_PACKAGES:
        try:
            out[p] = importlib.metadata.version(p)
        except importlib.metadata.PackageNotFoundError:
            pass
    return out


def _input_hashes(spec: StageSpec, ctx: StageContext) -> dict[str, Any]:
    hashes: dict[str, Any] = {}
    for key, path in spec.inputs(ctx).items():
        if path is None:
            hashes[key] = None
        else:
            p = Path(path)
            if not p.exists():
                raise PandoraError(
                    f"song {ctx.song.id!r}: stage {spec.name} needs {p} (input {key!r}); "
                    "run the earlier stages first (or `pandora-data build`)"
                )
            hashes[key] = {"path": str(p), "hash": file_hash(p)}
    params = spec.params(ctx)
    hashes["params"] = {"value": params, "hash": text_hash(json.dumps(params, sort_keys=True))}
    hashes["code"] = code_key(spec)
    return hashes


def code_key(spec: StageSpec) -> dict[str, Any]:
    """The stage's code in the skip-by-hash key: its VERSION and its modules' source hashes."""
    modules = sorted({f"pandora_data.stages.{spec.name}", *spec.code})
    sources = {m: _source_hash(m) for m in modules}
    return {"version": spec.version, "modules": sources,
            "hash": text_hash(json.dumps([spec.version, sources], sort_keys=True))}


@cache
def _source_hash(module: str) -> str | None:
    """The hash of a module's code, without its docstrings and comments.

    Docstrings here carry measured figures that are edited far more often than the code; a
    corpus of hundreds of songs must not redo hours of retargeting for a docstring. Anything
    the interpreter runs (statements, constants, names) still changes the hash.
    """
    found = importlib.util.find_spec(module)
    origin = found.origin if found is not None else None
    if not origin or not Path(origin).is_file():
        return None
    try:
        tree = ast.parse(Path(origin).read_text(encoding="utf-8"))
    except (SyntaxError, UnicodeDecodeError):
        return file_hash(origin)
    for node in ast.walk(tree):
        body = getattr(node, "body", None)
        if (isinstance(node, ast.Module | ast.ClassDef | ast.FunctionDef | ast.AsyncFunctionDef)
                and body and isinstance(body[0], ast.Expr)
                and isinstance(body[0].value, ast.Constant) and isinstance(body[0].value.value, str)):
            node.body = body[1:] or [ast.Pass()]
    return text_hash(ast.dump(tree, include_attributes=False))


def _same_inputs(old: dict[str, Any] | None, new: dict[str, Any]) -> bool:
    if not old or old.get("report_version") != REPORT_VERSION or old.get("status") != "ok":
        return False

    def h(d: dict) -> dict:
        return {k: (v or {}).get("hash") if isinstance(v, dict) else v for k, v in d.items()}

    return h(old.get("inputs", {})) == h(new)


def needs_midi_error(song: Song, stage: str) -> PandoraError:
    """The one line for a video-only song asked for a stage that needs its MIDI."""
    where = f"its [[songs]] entry in {song.manifest}" if song.manifest.endswith(".toml") else \
        "the command (--midi PATH_OR_URL)"
    return PandoraError(f"song {song.id!r} has no MIDI: {stage} and later stages need one; add "
                        f"midi = \"PATH_OR_URL\" to {where} (fetch, track, calibrate, depth and "
                        "view work without it)")


def run_stage(name: str, ctx: StageContext, force: bool = False) -> dict[str, Any]:
    """Runs one stage for one song unless its report shows identical inputs. Returns the report."""
    spec = load_stage(name)
    wd = ctx.wd
    if name in MIDI_STAGES and not ctx.song.has_midi:
        raise needs_midi_error(ctx.song, name)
    if not spec.applies(ctx.song):
        report = {"stage": name, "song": ctx.song.id, "status": "not-applicable",
                  "report_version": REPORT_VERSION}
        write_json(wd.report(name), report)
        return report
    wd.root.mkdir(parents=True, exist_ok=True)
    clean_temporaries(wd.root)
    inputs = _input_hashes(spec, ctx)
    old = wd.read_report(name)
    if not force and _same_inputs(old, inputs) and all(p.exists() for p in spec.outputs(ctx)):
        old["skipped"] = True
        return old
    t0 = time.perf_counter()
    body = spec.run(ctx)
    report = {
        "stage": name,
        "song": ctx.song.id,
        "status": "ok",
        "report_version": REPORT_VERSION,
        "inputs": inputs,
        "provenance": ctx.song.provenance(),
        "versions": package_versions(),
        **body,
        "timing_s": round(time.perf_counter() - t0, 3),
        "outputs": {str(p.relative_to(wd.root)): file_hash(p) for p in spec.outputs(ctx)
                    if p.exists()},
    }
    write_json(wd.report(name), report)
    report["skipped"] = False
    return report


def stages_through(last: str) -> list[str]:
    return list(STAGE_ORDER[: STAGE_ORDER.index(last) + 1])


def _lock_holder(path: Path) -> str:
    try:
        info = json.loads(path.read_text() or "{}")
        return f"pid {info.get('pid', '?')} ({info.get('command', '?')})"
    except (OSError, ValueError):
        return "another process"


@contextlib.contextmanager
def song_lock(root: Path, song_id: str, wait_s: float = 0.0,
              log: Callable[[str], None] = print) -> Iterator[None]:
    """Holds an exclusive ``flock`` on ``root/.lock`` while a process runs a song's stages.

    Two runs on one work dir would otherwise do the same work twice and delete each other's
    temporaries. The lock file records the holder's pid and command for the message; the kernel
    drops the lock when the holder exits, however it exits (a SIGKILL leaves no stale lock).

    Args:
        root: the song's work dir (created if missing).
        wait_s: how long to wait for a busy lock (s); 0 fails at once.

    Raises:
        SongBusy: another process holds the lock (after ``wait_s``).
    """
    root.mkdir(parents=True, exist_ok=True)
    path = root / LOCK_NAME
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        deadline = time.monotonic() + max(0.0, wait_s)
        said = False
        while True:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                holder = _lock_holder(path)
                if time.monotonic() >= deadline:
                    raise SongBusy(
                        f"song {song_id!r}: {root} is in use by {holder}; skipped: wait for that "
                        "run to finish (or stop it) and re-run, or use another -w") from None
                if not said:
                    log(f"song {song_id}: waiting for {holder}, which holds {path}")
                    said = True
                time.sleep(_LOCK_POLL_S)
        me = json.dumps({"pid": os.getpid(), "command": " ".join(
            [Path(sys.argv[0]).name, *sys.argv[1:]])[:200]})
        os.ftruncate(fd, 0)
        os.pwrite(fd, me.encode(), 0)
        yield
    finally:
        os.close(fd)  # closing the descriptor releases the flock


def _run_song(song: Song, workdir: str, stages: Sequence[str], options: dict, force: bool,
              queue: Any = None) -> SongResult:
    """Runs ``stages`` for one song; never raises (errors become the result)."""
    def log(msg: str) -> None:
        if queue is not None:
            queue.put(("log", song.id, msg, None, 0))
        else:
            print(msg)

    def progress(desc: str, total: int | None, advance: int) -> None:
        interrupts.check()  # stop at the next report of progress, even if the SIGINT was lost
        if queue is not None:
            queue.put(("progress", song.id, desc, total, advance))

    ctx = StageContext(song=song, wd=SongDir.of(workdir, song.id), options=options, log=log,
                       progress=progress)
    res = SongResult(song=song.id, ok=True)
    try:
        lock = song_lock(ctx.wd.root, song.id, float(options.get("lock.wait_s", 0.0)), log)
        lock.__enter__()
    except SongBusy as e:
        res.ok, res.error = False, str(e)
        return res
    st = stages[0] if stages else ""
    try:
        for st in stages:
            if queue is not None:
                queue.put(("stage", song.id, st, None, 0))
            try:
                res.reports[st] = run_stage(st, ctx, force=force)
            except PandoraError as e:
                res.ok, res.error = False, f"{st}: {e}"
                break
            except (KeyboardInterrupt, SystemExit):
                raise
            except Exception as e:  # noqa: BLE001 - one song's crash must not stop the others
                res.ok = False
                res.error = f"{st}: internal error {type(e).__name__}: {e}"
                tb = traceback.format_exc()
                ctx.wd.root.mkdir(parents=True, exist_ok=True)
                (ctx.wd.root / f"{st}.traceback.txt").write_text(tb)
                break
    except KeyboardInterrupt:
        raise Interrupted(f"song {song.id}, stage {st}") from None
    finally:
        lock.__exit__(None, None, None)
    return res


def run_songs(
    songs: Sequence[Song],
    workdir: Path | str,
    stages: Sequence[str],
    options: dict | None = None,
    force: bool = False,
    jobs: int = 1,
    executor: str = "local",
    show_progress: bool = True,
) -> list[SongResult]:
    """Runs ``stages`` for every song, in manifest order of results.

    Args:
        jobs: worker processes for the local executor (1 = in this process).
        executor: "local" or "ray" (Ray tasks per song; ``options['ray.address']`` to join a cluster).
    """
    return _executor(executor, jobs).run(songs, str(workdir), list(stages), dict(options or {}),
                                         force, _run_song, show_progress=show_progress)


def _executor(name: str, jobs: int) -> Executor:
    if name == "local":
        return LocalExecutor(jobs=jobs)
    if name == "ray":
        from pandora_data.scale import RayExecutor

        return RayExecutor()
    raise PandoraError(f"unknown executor {name!r}; use 'local' or 'ray'")
