"""`pandora`: train, evaluate and fine-tune residual DDIM diffusion policies (thin Typer app).

Each command parses its options, calls into :mod:`pandora_policy`, and prints the result.
User errors (:class:`pandora_data.errors.PandoraError`) print one line and exit 1.
"""

from __future__ import annotations

import functools
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import typer
from rich.console import Console

from cli.common import console as _err  # also silences third-party import noise
from cli.common import fail_on_user_error
from pandora_data.errors import PandoraError

app = typer.Typer(
    name="pandora",
    help="Residual DDIM diffusion policies on PANDORA shards: train, eval, finetune.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
_console = Console()


def _user_errors(fn: Callable[..., Any]) -> Callable[..., Any]:
    """Runs a command; a PandoraError or bad value becomes one line on stderr and exit 1."""

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            with fail_on_user_error(exit_code=1, also=(ValueError,)):
                return fn(*args, **kwargs)
        except KeyboardInterrupt:
            _err.print("interrupted (progress so far is checkpointed; use --resume)")
            raise typer.Exit(130) from None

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


def _check_dataset(path: Path) -> None:
    if not (path / "meta" / "info.json").is_file():
        raise PandoraError(f"--dataset {path}: not a shard store (no meta/info.json); build one "
                           "with `pandora-data build`")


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
    seed: int = typer.Option(0, help="Random seed."),
    max_steps: int | None = typer.Option(None, help="Stop after this many optimiser steps."),
    lr: float = typer.Option(1e-4, help="Peak learning rate."),
    val_fraction: float = typer.Option(0.1, help="Share of episodes held out for validation."),
    split: str = typer.Option("all", help="Dataset split to train on: train, val, test or all."),
    ddim_steps: int = typer.Option(10, help="Default DDIM steps stored in the checkpoint."),
    prediction: str = typer.Option("epsilon", help="Model output: epsilon (noise) or sample (x0)."),
    threads: int | None = typer.Option(None, help="torch CPU threads."),
    progress: bool = typer.Option(True, help="Show the progress bar."),
) -> None:
    """Train a residual DDIM diffusion policy (runs data-parallel under torchrun)."""
    from pandora_policy.policy import PolicyConfig
    from pandora_policy.train import TrainConfig
    from pandora_policy.train import train as run_train

    _check_dataset(dataset)
    if epochs < 1 or batch_size < 1:
        raise PandoraError("--epochs and --batch-size must be >= 1")
    if prediction not in ("epsilon", "sample"):
        raise PandoraError(f"--prediction {prediction}: use epsilon or sample")
    if out.exists() and (out / "train_state.pt").exists() and not resume:
        raise PandoraError(f"--out {out} already holds a run; pass --resume or pick a new --out")
    cfg = TrainConfig(dataset=str(dataset), out=str(out), epochs=epochs, batch_size=batch_size,
                      device=device, seed=seed, max_steps=max_steps, lr=lr,
                      val_fraction=val_fraction, split=split, threads=threads)
    pcfg = PolicyConfig(down_dims=_parse_dims(down_dims), residual=not no_residual,
                        use_fingertips=fingertips, ddim_steps=ddim_steps, prediction=prediction)
    summary = run_train(cfg, pcfg, resume=resume, progress=progress)
    if summary["world_size"] > 1 and not _is_rank0():
        return
    val = summary["val_loss"]
    _console.print(
        f"trained {summary['steps']} steps ({summary['epochs']} epochs) on {summary['device']}"
        f" x{summary['world_size']}: loss {summary['final_loss']:.4f}"
        + (f", val {val:.4f}" if val is not None else "")
        + f", {summary['samples_per_s']:.0f} samples/s -> {out}",
        highlight=False,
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
    split: str = typer.Option("all", help="Evaluate the songs of this dataset split: train, val, "
                              "test or all."),
) -> None:
    """Closed-loop RoboPianist rollouts: policy vs IK nominal; writes eval.json and eval.md."""
    import torch

    from pandora_policy.evaluate import evaluate, markdown_table

    _check_dataset(dataset)
    if threads:
        torch.set_num_threads(threads)
    song_list = [s.strip() for s in songs.split(",") if s.strip()] if songs else None
    result = evaluate(checkpoint, dataset, song_list, ddim_steps, no_residual, video, seed,
                      device, oracle=oracle, log=lambda m: _err.print(m, highlight=False),
                      split=split)
    _console.print(markdown_table(result), highlight=False, markup=False)
    _console.print(f"-> {checkpoint / 'eval' / 'eval.json'}", highlight=False)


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
    try:
        from pandora_policy import finetune as ft
    except ImportError:
        raise PandoraError("fine-tuning is not available in this install "
                           "(pandora_policy.finetune is missing)") from None
    _check_dataset(dataset)
    kwargs: dict[str, Any] = {"checkpoint": checkpoint, "dataset": dataset, "out": out,
                              "oracle": oracle, "seed": seed, "device": device}
    if songs:
        kwargs["songs"] = [s.strip() for s in songs.split(",") if s.strip()]
    optional = {"iterations": iterations, "rollouts_per_iter": rollouts_per_iter, "beta": beta,
                "ddim_steps": ddim_steps, "eta": eta, "lr": lr}
    kwargs |= {k: v for k, v in optional.items() if v is not None}
    kwargs["audio"] = audio
    kwargs["log"] = lambda m: _err.print(m, highlight=False)
    result = ft.run(**kwargs)
    if isinstance(result, dict):
        for key, value in result.items():
            if not isinstance(value, dict | list):
                _console.print(f"{key}: {value}", highlight=False)
    elif result is not None:
        _console.print(result, highlight=False)


def main() -> None:
    """Console-script entry point."""
    try:
        app()
    except BrokenPipeError:  # e.g. `pandora eval ... | head`
        sys.exit(1)
