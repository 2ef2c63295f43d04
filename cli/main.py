"""`pandora`: train, evaluate and fine-tune residual DDIM diffusion policies (thin Typer app).

Each command parses its options, calls into :mod:`pandora_policy`, and prints the result.
User errors (:class:`pandora_data.errors.PandoraError`, bad values) print one line and exit 2,
internal errors exit 1, Ctrl-C exits 130 (the exit codes of :mod:`cli.common`, shared with
`pandora-data`). Inputs (the dataset, a run dir) and outputs are checked before any work.
"""

from __future__ import annotations

import functools
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import typer
from rich.console import Console

from cli.common import (
    EXIT_FAILED,
    EXIT_INTERRUPTED,
    check_output,
    error_line,
    fail_on_user_error,
    run_app,
)
from cli.common import console as _err  # also silences third-party import noise
from pandora_data.errors import PandoraError

app = typer.Typer(
    name="pandora",
    help="Residual DDIM diffusion policies on PANDORA shards: train, eval, finetune.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
_console = Console()
_RUN_MIN_FREE_MIB = 64.0  # rough room a run dir needs (checkpoints of a small U-Net, logs)
_EVAL_MIN_FREE_MIB = 16.0


_ON_INTERRUPT = {
    "train": "the last checkpoint in --out is kept: re-run with --resume to continue from it",
    "eval": "nothing final was written: re-run the same command",
    "finetune": "re-run the same command to start the fine-tuning again",
}


def _user_errors(fn: Callable[..., Any]) -> Callable[..., Any]:
    """Runs a command; a PandoraError or bad value becomes one line on stderr and exit 2, Ctrl-C
    exits 130 with a line saying what a re-run does."""
    verb = fn.__name__.rstrip("_")

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        with fail_on_user_error(also=(ValueError,), on_interrupt=_ON_INTERRUPT.get(
                verb, "re-run the same command")):
            try:
                return fn(*args, **kwargs)
            except KeyboardInterrupt:
                from pandora_data.errors import Interrupted

                raise Interrupted(f"pandora {verb}") from None

    return wrapper


def _parse_dims(text: str) -> tuple[int, ...]:
    try:
        dims = tuple(int(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise PandoraError(f"--down-dims {text!r}: expected comma-separated integers, "
                           "e.g. 64,128,256,512") from None
    if not dims or min(dims) <= 0:
        raise PandoraError(f"--down-dims {text!r}: expected positive integers")
    return dims


def _check_dataset(path: Path, full: bool = False) -> None:
    """The dataset is a whole shard store (``full``: also everything `pandora-data validate`
    checks, so that training never runs on data that validate rejects)."""
    from pandora_data import checks

    if not (path / "meta" / "info.json").is_file():
        raise PandoraError(f"--dataset {path}: not a shard store (no meta/info.json); build one "
                           "with `pandora-data build`")
    checks.require_whole_shards(path, "--dataset")
    if full:
        from pandora_data import shards

        problems = shards.validate(path)
        if problems:
            more = f" (and {len(problems) - 1} more)" if len(problems) > 1 else ""
            raise PandoraError(f"--dataset {path}: fails validation: {problems[0]}{more}; see "
                               f"`pandora-data validate {path}` and rebuild it")


def _check_run_dir(run_dir: Path, option: str, state: bool = False) -> None:
    """A run dir's checkpoint files load (whole weights, complete JSON); one line naming the
    damaged file otherwise. ``state``: also ``train_state.pt`` (for --resume)."""
    import json

    if not run_dir.is_dir():
        raise PandoraError(f"{option} {run_dir}: no such run dir; give a folder written by "
                           "`pandora train --out`")
    broken = "the run dir is damaged: copy it again or retrain"
    for name in ("config.json", "normalizer.json"):
        p = run_dir / name
        if not p.is_file():
            raise PandoraError(f"{option} {run_dir}: missing {name}; is this a `pandora train` "
                               "run dir?")
        try:
            doc = json.loads(p.read_text())
        except (UnicodeDecodeError, ValueError) as e:
            raise PandoraError(f"{p}: not valid JSON ({str(e).splitlines()[0]}); {broken}"
                               ) from None
        try:
            if name == "config.json":
                from pandora_policy.policy import PolicyConfig

                PolicyConfig.from_json(doc["policy"])
            else:
                from pandora_policy.data import Normalizer

                Normalizer.from_json(doc)
        except KeyError as e:
            raise PandoraError(f"{p}: lacks key {e}; {broken}") from None
        except (TypeError, ValueError, AttributeError) as e:
            raise PandoraError(f"{p}: malformed ({type(e).__name__}: {e}); {broken}") from None
    weights = run_dir / "model.safetensors"
    if not weights.is_file():
        raise PandoraError(f"{option} {run_dir}: missing model.safetensors; is this a `pandora "
                           "train` run dir?")
    try:
        from safetensors import safe_open

        with safe_open(str(weights), "pt") as f:
            for k in f.keys():  # noqa: SIM118 - safe_open has keys(), not __iter__
                f.get_slice(k)
    except Exception as e:  # noqa: BLE001 - safetensors raises its own error types
        raise PandoraError(f"{weights}: unreadable weights ({str(e).splitlines()[0]}); "
                           f"{broken}") from None
    if state:
        st = run_dir / "train_state.pt"
        if not st.is_file():
            raise PandoraError(f"--resume: {st} does not exist; start without --resume")
        import torch

        try:
            torch.load(st, map_location="cpu", weights_only=True)
        except Exception as e:  # noqa: BLE001 - torch raises RuntimeError/EOFError/pickle errors
            raise PandoraError(f"{st}: unreadable training state ({str(e).splitlines()[0]}); "
                               "the last checkpoint is damaged: start a new --out without "
                               "--resume") from None


@app.command()
@_user_errors
def train(
    dataset: Path = typer.Option(..., "--dataset", help="Shard store (pandora-data build)."),
    out: Path = typer.Option(..., "--out", help="Run directory, e.g. runs/NAME."),
    epochs: int = typer.Option(100, help="Training epochs."),
    batch_size: int = typer.Option(64, help="Batch size per process."),
    down_dims: str = typer.Option("64,128,256,512", help="U-Net channels per level."),
    device: str = typer.Option("auto", help="auto (CUDA if available), cpu, cuda."),
    resume: bool = typer.Option(False, "--resume", help="Continue the run in --out."),
    no_residual: bool = typer.Option(False, "--no-residual",
                                     help="Predict absolute actions (ablation)."),
    fingertips: bool = typer.Option(False, "--fingertips",
                                    help="Condition on observation.fingertips too."),
    nominal_cond: bool = typer.Option(False, "--nominal-cond/--no-nominal-cond",
                                      help="Condition on action.nominal (the IK plan's action) "
                                      "of the observed steps."),
    local_nominal: bool = typer.Option(False, "--local-nominal/--no-local-nominal",
                                       help="Give the denoiser action.nominal of every "
                                       "predicted step, aligned with the chunk."),
    seed: int = typer.Option(0, help="Random seed."),
    max_steps: int | None = typer.Option(None, help="Stop after this many optimiser steps."),
    lr: float = typer.Option(1e-4, help="Peak learning rate."),
    val_fraction: float = typer.Option(0.1, help="Share of episodes held out for validation."),
    split: str = typer.Option("all", help="Dataset split to train on: train, val, test or all."),
    max_songs: int | None = typer.Option(None, help="Train on the split's first N songs only "
                                         "(nested subsets, ranked by the song-id hash)."),
    ddim_steps: int = typer.Option(10, help="Default DDIM steps stored in the checkpoint."),
    prediction: str = typer.Option("sample", help="Model output: sample (x0, learns on CPU "
                                   "schedules) or epsilon (noise)."),
    target_scaling: str = typer.Option("minmax", help="Residual targets normalised by their "
                                       "range to [-1, 1] (minmax) or by mean and std "
                                       "(standard)."),
    threads: int | None = typer.Option(None, help="torch CPU threads."),
    progress: bool = typer.Option(True, help="Show the progress bar."),
) -> None:
    """Train a residual DDIM diffusion policy (runs data-parallel under torchrun)."""
    if epochs < 1 or batch_size < 1:
        raise PandoraError("--epochs and --batch-size must be >= 1")
    if max_steps is not None and max_steps < 1:
        raise PandoraError(f"--max-steps {max_steps}: give >= 1 (or leave it out to train for "
                           "--epochs)")
    if not 0.0 <= val_fraction < 1.0:
        raise PandoraError(f"--val-fraction {val_fraction}: give a share in [0, 1)")
    if not lr > 0:  # also NaN
        raise PandoraError(f"--lr {lr}: give a positive learning rate")
    if max_songs is not None and max_songs < 1:
        raise PandoraError(f"--max-songs {max_songs}: give >= 1 (or leave it out for every song)")
    if prediction not in ("epsilon", "sample"):
        raise PandoraError(f"--prediction {prediction}: use epsilon or sample")
    if target_scaling not in ("minmax", "standard"):
        raise PandoraError(f"--target-scaling {target_scaling}: use minmax or standard")
    if target_scaling == "standard" and no_residual:
        raise PandoraError("--target-scaling standard is for residual targets; drop it or "
                           "--no-residual")
    check_output(out, "--out", _RUN_MIN_FREE_MIB)
    if out.exists() and (out / "train_state.pt").exists() and not resume:
        raise PandoraError(f"--out {out} already holds a run; pass --resume or pick a new --out")
    if resume:
        _check_run_dir(out, "--out", state=True)
    _check_dataset(dataset, full=True)
    dims = _parse_dims(down_dims)
    from pandora_policy.policy import PolicyConfig  # torch: after the quick checks
    from pandora_policy.train import TrainConfig
    from pandora_policy.train import train as run_train

    cfg = TrainConfig(dataset=str(dataset), out=str(out), epochs=epochs, batch_size=batch_size,
                      device=device, seed=seed, max_steps=max_steps, lr=lr,
                      val_fraction=val_fraction, split=split, threads=threads,
                      max_songs=max_songs)
    pcfg = PolicyConfig(down_dims=dims, residual=not no_residual,
                        use_fingertips=fingertips, use_nominal=nominal_cond,
                        local_nominal=local_nominal, ddim_steps=ddim_steps, prediction=prediction,
                        target_scaling=target_scaling)
    summary = run_train(cfg, pcfg, resume=resume, progress=progress)
    if summary["world_size"] > 1 and not _is_rank0():
        return
    val = summary["val_loss"]
    _console.print(
        f"trained {summary['steps']} steps ({summary['epochs']} epochs) on {summary['device']}"
        f" x{summary['world_size']}: loss {summary['final_loss']:.4f}"
        + (f", val {val:.4f}" if val is not None else "")
        + f", {summary['samples_per_s']:.0f} samples/s -> {out}",
        highlight=False, markup=False,
    )


def _is_rank0() -> bool:
    import os

    return os.environ.get("RANK", "0") == "0"


@app.command("eval")
@_user_errors
def eval_(
    checkpoint: Path = typer.Option(..., "--checkpoint", help="Run directory from `pandora train`."),
    dataset: Path = typer.Option(..., "--dataset", help="Shard store with the songs."),
    songs: str | None = typer.Option(
        None, help="Comma-separated song ids (default: all); a MIDI path or robopianist:<file> "
        "with no episode gets its nominal from the MIDI-only planner + IK."),
    no_residual: bool = typer.Option(False, "--no-residual",
                                     help="Expect an absolute-action (ablation) checkpoint."),
    ddim_steps: int | None = typer.Option(None, help="DDIM steps (default: the checkpoint's)."),
    video: bool = typer.Option(False, "--video", help="Render <song>.mp4 (MUJOCO_GL=egl)."),
    seed: int = typer.Option(0, help="DDIM noise seed."),
    device: str = typer.Option("cpu", help="Policy device."),
    oracle: str = typer.Option("local", help="Reward oracle for reward terms: local|none|http."),
    threads: int | None = typer.Option(1, help="torch CPU threads (1 is fastest for batch 1)."),
    jobs: int = typer.Option(1, "--jobs", "-j", min=1, help="Songs evaluated in parallel "
                             "(processes); each batches DDIM across its songs' rollouts."),
    split: str = typer.Option("all", help="Evaluate the songs of this dataset split: train, val, "
                              "test or all."),
    out: Path | None = typer.Option(None, "--out", help="Folder for eval.json and eval.md "
                                    "(default: <checkpoint>/eval)."),
    n_act: int | None = typer.Option(None, "--n-act", min=1, help="Steps of each sampled "
                                     "chunk executed before the next (default: the checkpoint's, 8)."),
    temperature: float | None = typer.Option(None, help="Scale of the DDIM initial noise "
                                             "(default: the checkpoint's, 0: deterministic; 1: "
                                             "samples)."),
) -> None:
    """Closed-loop RoboPianist rollouts: policy vs open-loop nominal (and the expert, where the song has
    an episode); writes eval.json and eval.md."""
    _check_run_dir(checkpoint, "--checkpoint")
    out = out if out is not None else checkpoint / "eval"
    check_output(out, "--out" if out != checkpoint / "eval" else "--checkpoint", _EVAL_MIN_FREE_MIB)
    _check_dataset(dataset)
    import torch

    from pandora_policy.evaluate import evaluate, markdown_table

    if threads:
        torch.set_num_threads(threads)
    song_list = [s.strip() for s in songs.split(",") if s.strip()] if songs else None
    result = evaluate(checkpoint, dataset, song_list, ddim_steps, no_residual, video, seed,
                      device, oracle=oracle, log=lambda m: _err.print(m, highlight=False, markup=False),
                      jobs=jobs, split=split, out_dir=out, n_act=n_act,
                      temperature=temperature)
    _console.print(markdown_table(result), highlight=False, markup=False)
    _console.print(f"-> {out / 'eval.json'}", highlight=False, markup=False)


# --------------------------------------------------------------------------------------------
# finetune: reward-weighted fine-tuning lives in pandora_policy.finetune (the rewards issue).
# --------------------------------------------------------------------------------------------


@app.command()
@_user_errors
def finetune(
    checkpoint: Path = typer.Option(..., "--checkpoint", help="Run directory to fine-tune."),
    dataset: Path = typer.Option(..., "--dataset", help="Shard store with the songs."),
    out: Path | None = typer.Option(None, "--out", help="Output run dir (default: new dir)."),
    oracle: str = typer.Option("local", help="Oracle for the LLM term: none|local|http."),
    songs: str | None = typer.Option(None, help="Comma-separated song ids (default: all)."),
    iterations: int | None = typer.Option(None, help="Fine-tuning iterations."),
    rollouts_per_iter: int | None = typer.Option(None, help="Rollouts per iteration."),
    beta: float | None = typer.Option(None, help="Temperature of the exp(R/beta) weights."),
    ddim_steps: int | None = typer.Option(None, help="DDIM steps of the rollouts."),
    eta: float | None = typer.Option(None, help="DDIM eta of the (stochastic) rollouts."),
    lr: float | None = typer.Option(None, help="Fine-tuning learning rate."),
    audio: bool = typer.Option(True, help="Include the audio term (slower)."),
    seed: int = typer.Option(0, help="Random seed."),
    device: str = typer.Option("auto", help="auto, cpu, cuda."),
) -> None:
    """Reward-weighted fine-tuning with the composite reward (see pandora_policy.finetune)."""
    _check_run_dir(checkpoint, "--checkpoint")
    if out is not None:
        check_output(out, "--out", _RUN_MIN_FREE_MIB)
    _check_dataset(dataset)
    try:
        from pandora_policy import finetune as ft
    except ImportError:
        raise PandoraError("fine-tuning is not available in this install "
                           "(pandora_policy.finetune is missing)") from None
    kwargs: dict[str, Any] = {"checkpoint": checkpoint, "dataset": dataset, "out": out,
                              "oracle": oracle, "seed": seed, "device": device}
    if songs:
        kwargs["songs"] = [s.strip() for s in songs.split(",") if s.strip()]
    optional = {"iterations": iterations, "rollouts_per_iter": rollouts_per_iter, "beta": beta,
                "ddim_steps": ddim_steps, "eta": eta, "lr": lr}
    kwargs |= {k: v for k, v in optional.items() if v is not None}
    kwargs["audio"] = audio
    kwargs["log"] = lambda m: _err.print(m, highlight=False, markup=False)
    result = ft.run(**kwargs)
    if isinstance(result, dict):
        for key, value in result.items():
            if not isinstance(value, dict | list):
                _console.print(f"{key}: {value}", highlight=False, markup=False)
    elif result is not None:
        _console.print(result, highlight=False, markup=False)


def main() -> None:
    """Console-script entry point."""
    try:
        run_app(app)
    except KeyboardInterrupt:  # outside a command (e.g. while importing): nothing was written
        error_line("interrupted; nothing was written: re-run the same command")
        sys.exit(EXIT_INTERRUPTED)
    except BrokenPipeError:  # e.g. `pandora eval ... | head`
        sys.exit(EXIT_FAILED)
