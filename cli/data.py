"""`pandora-data`: per-song dataset stages, build, shards, view. Thin: parse, call, print."""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path
from typing import Annotated

import typer

from cli.common import (
    EXIT_FAILED,
    EXIT_INTERRUPTED,
    check_output,
    console,
    error_line,
    fail_on_user_error,
    run_app,
    say,
)

app = typer.Typer(
    name="pandora-data",
    help="Turn piano videos + MIDI into RoboPianist datasets (stages, shards, Rerun view).",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)

Target = Annotated[str, typer.Argument(help="Manifest (.toml), or one video/MIDI path or URL.")]
Workdir = Annotated[Path, typer.Option("--workdir", "-w", help="Per-song work folder root.")]
MidiOpt = Annotated[str | None, typer.Option("--midi", help="MIDI for a single video target.")]
SongOpt = Annotated[list[str] | None, typer.Option("--song", help="Only these song ids.")]
ForceOpt = Annotated[bool, typer.Option("--force", help="Rerun even if inputs are unchanged.")]
JobsOpt = Annotated[int, typer.Option("--jobs", "-j", min=1, help="Songs in parallel.")]
ExecOpt = Annotated[str, typer.Option("--executor", help="local | ray")]
RayOpt = Annotated[str | None, typer.Option("--ray-address", help="Existing Ray cluster.")]
HeightOpt = Annotated[int | None, typer.Option("--max-height",
                                               help="fetch: video height cap (px); = fetch.max_height.")]
ModelOpt = Annotated[Path | None, typer.Option("--model", help="track: HandLandmarker .task.")]
NoSmoothOpt = Annotated[bool, typer.Option("--no-smooth", help="track: no One-Euro smoothing.")]
SetOpt = Annotated[list[str] | None, typer.Option(
    "--set", metavar="STAGE.FIELD=VALUE",
    help="Set a stage option for this run, e.g. --set align.drift=true (repeatable; overrides the "
         "manifest's songs.options tables and the named flags).")]
BackendOpt = Annotated[str | None, typer.Option("--depth-backend",
                                                help="depth: auto|plane|depth-anything")]
WeightsOpt = Annotated[Path | None, typer.Option("--depth-weights", help="DepthAnything dir.")]
StrideOpt = Annotated[int | None, typer.Option("--depth-stride", min=1,
                                              help="depth: net every N frames.")]
TrackJobsOpt = Annotated[int | None, typer.Option("--track-jobs", min=1,
                                                 help="track: processes per video.")]

_DEFAULT_WORKDIR = Path("work")
# Rough free space checked before work starts (MiB): a song's work dir holds its video, audio,
# tables and reports; a shard dataset is a few MiB per minute of episodes.
_WORKDIR_MIN_FREE_MIB = 64.0
_SHARDS_MIN_FREE_MIB = 16.0
_SAVE_MIN_FREE_MIB = 16.0
_BYTES_PER_MIB = 1 << 20
_WORK_PER_VIDEO_BYTE = 2.0  # a fetched video is copied, and its decoded audio is about as big


def _options(max_height: int | None, model: Path | None, no_smooth: bool,
             depth_backend: str | None, depth_weights: Path | None, depth_stride: int | None,
             ray_address: str | None, track_jobs: int | None = None,
             assignments: list[str] | None = None) -> dict:
    """The run's options: the named flags that were given, then ``--set stage.field=value``
    (later wins), validated against the stage configs before any work starts."""
    from pandora_data.config import check_options, parse_assignments

    named = {"fetch.max_height": max_height, "track.model": model,
             "track.smooth": False if no_smooth else None, "track.jobs": track_jobs,
             "depth.backend": depth_backend, "depth.weights": depth_weights,
             "depth.stride": depth_stride}
    opts: dict = {k: str(v) if isinstance(v, Path) else v for k, v in named.items()
                  if v is not None}
    if ray_address:
        opts["ray.address"] = ray_address
    opts.update(parse_assignments(assignments or []))
    check_options(opts, "command line")
    return opts


def _select(target: str, midi: str | None, songs: list[str] | None):
    from pandora_data import manifest
    from pandora_data.errors import PandoraError, choices_hint

    all_songs = manifest.load_any(target, midi)
    if not songs:
        return all_songs
    known = {s.id for s in all_songs}
    missing = [s for s in songs if s not in known]
    if missing:
        raise PandoraError(f"{target}: no song {missing[0]!r}; "
                           f"{choices_hint(missing[0], list(known))}")
    return [s for s in all_songs if s.id in songs]


def _workdir_need_mib(songs: list) -> float:
    """Rough free space a run needs in the work dir (MiB): local videos twice over, plus a floor."""
    total = 0
    for s in songs:
        if s.video and Path(s.video).is_file():
            total += Path(s.video).stat().st_size
    return _WORKDIR_MIN_FREE_MIB + _WORK_PER_VIDEO_BYTE * total / _BYTES_PER_MIB


def _run(stages: list[str], target: str, workdir: Path, midi: str | None, song: list[str] | None,
         force: bool, jobs: int, executor: str, options: dict,
         outputs: tuple[tuple[Path, str, float], ...] = ()) -> tuple[list, list]:
    """Runs ``stages`` for the selected songs; returns (songs, results), exits 1 if any failed.

    Before any work: the songs are loaded and checked, the work dir and ``outputs`` (``(path,
    option, MiB needed)``) are checked writable with room, and songs without the MIDI that a
    stage needs are failed at once (all of them: a user error, exit 2).
    """
    from pandora_data import runner

    selected = _select(target, midi, song)
    check_output(workdir, "-w", _workdir_need_mib(selected))
    for path, option, need in outputs:
        check_output(path, option, need)
    wants_midi = [st for st in stages if st in runner.MIDI_STAGES]
    no_midi = [s for s in selected if not s.has_midi] if wants_midi else []
    if no_midi and len(no_midi) == len(selected):
        raise runner.needs_midi_error(no_midi[0], wants_midi[0])
    runnable = [s for s in selected if s.has_midi] if no_midi else selected
    results = runner.run_songs(runnable, workdir, stages, options=options, force=force,
                               jobs=jobs, executor=executor)
    results += [runner.SongResult(song=s.id, ok=False,
                                  error=str(runner.needs_midi_error(s, wants_midi[0])))
                for s in no_midi]
    failed = [r for r in results if not r.ok]
    for r in results:
        if r.ok:
            parts = []
            for st, rep in r.reports.items():
                status = "skipped" if rep.get("skipped") else rep.get("status", "ok")
                parts.append(f"{st}:{status}")
            say(f"{r.song}  " + " ".join(parts), "ok", "green")
    for r in failed:
        say(f"{r.song}: {r.error}", "FAILED", "red")
    if failed:
        say(f"{len(failed)} of {len(results)} songs failed; finished stages are kept, fix the "
            "line(s) above and re-run", "", "")
        raise typer.Exit(EXIT_FAILED)
    return selected, results


def _stage_command(stage: str) -> None:
    from pandora_data.runner import stages_through

    def cmd(
        target: Target,
        workdir: Workdir = _DEFAULT_WORKDIR,
        midi: MidiOpt = None,
        song: SongOpt = None,
        force: ForceOpt = False,
        jobs: JobsOpt = 1,
        executor: ExecOpt = "local",
        ray_address: RayOpt = None,
        max_height: HeightOpt = None,
        model: ModelOpt = None,
        no_smooth: NoSmoothOpt = False,
        depth_backend: BackendOpt = None,
        depth_weights: WeightsOpt = None,
        depth_stride: StrideOpt = None,
        track_jobs: TrackJobsOpt = None,
        set_: SetOpt = None,
        upstream: Annotated[bool, typer.Option(
            "--with-upstream/--only", help="Also run (or skip-check) the earlier stages.")] = True,
    ) -> None:
        with fail_on_user_error():
            stages = stages_through(stage) if upstream else [stage]
            opts = _options(max_height, model, no_smooth, depth_backend, depth_weights,
                            depth_stride, ray_address, track_jobs, set_)
            _run(stages, target, workdir, midi, song, force, jobs, executor, opts)

    cmd.__doc__ = f"Run the {stage} stage (and, unless --only, the stages before it) per song."
    app.command(name=stage)(cmd)


for _stage in ("fetch", "track", "calibrate", "depth", "align", "retarget"):
    _stage_command(_stage)


@app.command()
def build(
    target: Target,
    out: Annotated[Path, typer.Option("--out", "-o", help="Shard dataset folder to write.")],
    workdir: Workdir = _DEFAULT_WORKDIR,
    midi: MidiOpt = None,
    song: SongOpt = None,
    force: ForceOpt = False,
    jobs: JobsOpt = 1,
    executor: ExecOpt = "local",
    ray_address: RayOpt = None,
    max_height: HeightOpt = None,
    model: ModelOpt = None,
    no_smooth: NoSmoothOpt = False,
    depth_backend: BackendOpt = None,
    depth_weights: WeightsOpt = None,
    depth_stride: StrideOpt = None,
    track_jobs: TrackJobsOpt = None,
    set_: SetOpt = None,
) -> None:
    """Run every stage for every song, then write LeRobot-v3 episode shards."""
    with fail_on_user_error():
        from pandora_data import shards
        from pandora_data.runner import STAGE_ORDER

        opts = _options(max_height, model, no_smooth, depth_backend, depth_weights, depth_stride,
                        ray_address, track_jobs, set_)
        _check_shards_out(out)
        selected, results = _run(list(STAGE_ORDER), target, workdir, midi, song, force, jobs,
                                 executor, opts, outputs=((out, "--out", _SHARDS_MIN_FREE_MIB),))
        summary = shards.build_from_workdir(selected, workdir, out)
        for r in results:
            rep = r.reports.get("retarget", {})
            rp = rep.get("replay") or {}
            if rp:
                say(f"  {r.song}: replay F1 {rp.get('f1', float('nan')):.3f}, "
                    f"onset F1 {rp.get('onset_f1', float('nan')):.3f}")
        say(f"wrote {out}: {json.dumps(summary, default=str)}")


@app.command()
def corpus(
    collection: Annotated[str, typer.Argument(help="bach-chorales | piano (music21's corpus).")],
    out: Annotated[Path, typer.Option("--out", "-o", help="Manifest (.toml) to write.")],
    limit: Annotated[int | None, typer.Option("--limit", min=1, help="First N songs only.")] = None,
) -> None:
    """Write a manifest of a named collection of music21's bundled (public-domain) corpus."""
    with fail_on_user_error():
        from pandora_data.music import corpus as mcorpus
        from pandora_data.workdir import write_text

        pieces = mcorpus.collection(collection, limit)
        write_text(out, mcorpus.manifest_text(
            pieces, f"{collection}: {len(pieces)} songs from music21's corpus"))
        say(f"wrote {out}: {len(pieces)} songs ({collection}); build them with "
            f"`pandora-data build {out} --out shards/{out.stem} -j 2`")


@app.command()
def validate(shards_dir: Annotated[Path, typer.Argument(help="Shard dataset folder.")]) -> None:
    """Check a shard dataset: schema, index continuity, NaN/inf, stats vs data."""
    with fail_on_user_error():
        from pandora_data import checks, shards
        from pandora_data.errors import PandoraError

        _check_dataset_dir(shards_dir)
        if not (shards_dir / "meta" / "info.json").is_file():
            raise PandoraError(f"{shards_dir}: not a shards folder (no meta/info.json); give "
                               "the folder written by `pandora-data build --out`")
        problems = checks.shard_files(shards_dir) or shards.validate(shards_dir)
        if problems:
            for p in problems:
                say(p, "invalid", "red")
            raise typer.Exit(EXIT_FAILED)
        say(str(shards_dir), "valid", "green")


def _check_shards_out(out: Path) -> None:
    """``build --out`` must be new, empty, or an earlier shard dataset (which is replaced)."""
    from pandora_data.errors import PandoraError

    if out.is_dir() and any(out.iterdir()) and not (out / "meta" / "info.json").is_file():
        raise PandoraError(f"--out {out}: exists and is not a shard dataset; choose another "
                           "--out or remove it")


def _check_dataset_dir(path: Path) -> None:
    from pandora_data.errors import PandoraError

    if not path.exists():
        raise PandoraError(f"{path}: no such folder; give a shard dataset folder written by "
                           "`pandora-data build --out`")
    if not path.is_dir():
        raise PandoraError(f"{path}: is a file; give the shard dataset folder (the one holding "
                           "meta/info.json)")


def _lost(causes: dict[str, float] | None) -> str:
    """The goal's key-down time the plan did not command / the physics did not follow."""
    from pandora_data.metrics import lost_to

    if not causes:
        return "-"  # shards built before the retarget stage reported the causes
    return " / ".join(f"{v:.3f}" for v in lost_to(causes))


@app.command()
def info(shards_dir: Annotated[Path, typer.Argument(help="Shard dataset folder.")],
         as_json: Annotated[bool, typer.Option("--json", help="Print JSON.")] = False) -> None:
    """Songs, frames, duration and features of a shard dataset."""
    with fail_on_user_error():
        from pandora_data import checks, shards

        _check_dataset_dir(shards_dir)
        checks.require_whole_shards(shards_dir)
        d = shards.info(shards_dir)
        if as_json:
            print(json.dumps(d, indent=2, default=str))
            return
        from rich.markup import escape
        from rich.table import Table

        t = Table(title=escape(str(shards_dir)))
        for c in ("song", "split", "frames", "duration (s)", "expert F1 / onset F1 / coverage",
                  "key-down lost: plan / physics"):
            t.add_column(c)
        for s in d["songs"]:
            rep = s.get("replay") or {}
            figs = " / ".join(f"{rep[k]:.3f}" if k in rep else "-"
                              for k in ("f1", "onset_f1", "coverage"))
            t.add_row(escape(str(s["id"])), escape(str(s.get("split") or "-")), str(s["frames"]),
                      f"{s['duration_s']:.1f}", figs,
                      _lost((s.get("coverage_causes") or {}).get("replay")))
        console.print(t)
        say(f"{d['total_frames']} frames, {d['duration_s']:.1f} s")
        for f in d["features"]:
            say(f"  {f['name']}: {f['dtype']} {f['shape']}")


@app.command()
def models(
    task: Annotated[Path | None, typer.Option("--task", help="Use this .task file.")] = None,
    cache_dir: Annotated[Path | None, typer.Option("--cache-dir", help="Model cache.")] = None,
) -> None:
    """Provision the MediaPipe HandLandmarker model (.task) and say where it came from."""
    with fail_on_user_error():
        from pandora_data.vision import models as vmodels

        m = vmodels.provision(task=task, cache_dir=cache_dir, log=say)
        say(f"hand model: {m.path} ({m.how})")


@app.command()
def view(
    target: Target,
    song: Annotated[str, typer.Option("--song", help="Song id to show.")],
    workdir: Workdir = _DEFAULT_WORKDIR,
    midi: MidiOpt = None,
    save: Annotated[Path | None, typer.Option("--save", help="Write an .rrd file.")] = None,
    spawn: Annotated[bool, typer.Option(
        "--spawn", help="Open the native Rerun viewer (needs a display).")] = False,
    serve: Annotated[bool, typer.Option(
        "--serve", help="Serve a web viewer on 127.0.0.1 and print its address.")] = False,
    max_frames: Annotated[int | None, typer.Option(
        "--max-frames", min=1, help="Only video frames below this (and their steps).")] = None,
) -> None:
    """Log one song to Rerun: video + landmarks, the human and the robot in 3D, notes, F1."""
    with fail_on_user_error():
        from pandora_data import viz
        from pandora_data.errors import PandoraError
        from pandora_data.workdir import SongDir

        if not (save or spawn or serve):
            raise PandoraError("view: say where to show it: --save out.rrd, --spawn or --serve")
        (s,) = _select(target, midi, [song])
        if save is not None:
            check_output(save, "--save", _SAVE_MIN_FREE_MIB, folder=False)
        counts = viz.log_song(s, SongDir.of(workdir, s.id), save=save, spawn=spawn, serve=serve,
                              max_frames=max_frames, log=say)
        viewer = counts.pop("viewer", None)
        entities = counts.pop("entities", [])
        web_url = counts.pop("web_url", None)
        say(f"logged {s.id}: {len(entities)} entities, {json.dumps(counts)}"
            + (f" -> {save}" if save else ""))
        if viewer is not None:
            import signal
            import time

            def stop(*_: object) -> None:
                raise KeyboardInterrupt

            signal.signal(signal.SIGTERM, stop)  # `kill` stops the server too, not only Ctrl-C
            say(f"open {web_url} in a browser (served on 127.0.0.1 only; Ctrl-C stops)")
            try:
                while viewer.process.poll() is None:
                    time.sleep(1)
            except KeyboardInterrupt:
                pass
            finally:
                viewer.stop()


def main() -> None:
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    try:
        run_app(app)
    except KeyboardInterrupt:  # outside a command (e.g. while importing): nothing was written
        error_line("interrupted; finished work is kept: re-run the same command to resume")
        sys.exit(EXIT_INTERRUPTED)
    except BrokenPipeError:  # e.g. `pandora-data info x --json | head`
        sys.exit(EXIT_FAILED)


if __name__ == "__main__":
    main()
