"""The metric definitions: RoboPianist's key-press precision/recall/F1 and note-onset F1.

Every figure PANDORA reports about a performance (retarget reports, ``pandora eval``) comes from
here, so the numbers mean the same thing everywhere.

* :func:`robopianist_prf` is exactly ``robopianist/wrappers/evaluation.py``'s
  ``MidiEvaluationWrapper._compute_key_press_metrics``: per control step, sklearn's binary
  precision/recall/F1 of the 88 key activations against the step's goal keys with
  ``zero_division=1``, then the mean over steps. (Vectorised here; the tests check it against
  sklearn and against the wrapper on a real rollout.) Silent steps played silently score 1, so
  this metric rewards silence.
* :func:`onset_f1` scores notes instead of steps: a goal onset (a key turning on in the goal) is
  hit when that key goes down within ``tolerance_steps`` of it; key-down onsets that hit no goal
  onset are false positives. Silence scores 0 recall, so it is not rewarded.
"""

from __future__ import annotations

import numpy as np

from pandora_data.schema import NUM_KEYS

ONSET_TOLERANCE_STEPS = 1  # a key-down this many control steps from a goal onset still hits it


def _keys(a: np.ndarray) -> np.ndarray:
    a = np.asarray(a)
    if a.ndim != 2 or a.shape[1] < NUM_KEYS:
        raise ValueError(f"expected (T, >=88) key arrays, got shape {a.shape}")
    return a[:, :NUM_KEYS] > 0.5


def robopianist_prf(key_states: np.ndarray, goals: np.ndarray) -> dict[str, float]:
    """RoboPianist's per-step key-press precision/recall/F1, averaged over steps.

    Args:
        key_states: (T, 88) key activations after each step (bool or 0/1).
        goals: (T, 88) or (T, 89) goal keys of each step (the sustain column is ignored).

    Returns:
        ``{"precision", "recall", "f1"}`` (floats in [0, 1]; 0 steps -> all 0.0).
    """
    pred, true = _keys(key_states), _keys(goals)
    if len(pred) != len(true):
        raise ValueError(f"key_states has {len(pred)} steps, goals {len(true)}")
    if len(pred) == 0:
        return {"precision": 0.0, "recall": 0.0, "f1": 0.0}
    tp = (pred & true).sum(axis=1).astype(np.float64)
    fp = (pred & ~true).sum(axis=1)
    fn = (~pred & true).sum(axis=1)
    # sklearn with zero_division=1: an undefined ratio (0/0) counts as 1.
    with np.errstate(invalid="ignore", divide="ignore"):
        precision = np.where(tp + fp > 0, tp / (tp + fp), 1.0)
        recall = np.where(tp + fn > 0, tp / (tp + fn), 1.0)
        f1 = np.where(2 * tp + fp + fn > 0, 2 * tp / (2 * tp + fp + fn), 1.0)
    return {"precision": float(precision.mean()), "recall": float(recall.mean()),
            "f1": float(f1.mean())}


def _onsets(on: np.ndarray) -> np.ndarray:
    """(n, 2) [step, key] where ``on`` switches from off to on (step 0 counts if on)."""
    prev = np.zeros_like(on)
    prev[1:] = on[:-1]
    return np.argwhere(on & ~prev)


def onset_f1(key_states: np.ndarray, goals: np.ndarray,
             tolerance_steps: int = ONSET_TOLERANCE_STEPS) -> dict:
    """Note-onset precision/recall/F1 with a timing tolerance.

    Args:
        key_states: (T, 88) key activations after each step.
        goals: (T, 88) or (T, 89) goal keys per step. A re-struck note has a one-step gap in
            RoboPianist's goals, so each note is one onset.
        tolerance_steps: a key-down counts for a goal onset within +-this many steps.

    Returns:
        ``{"precision", "recall", "f1", "tp", "fp", "fn", "n_goal"}``. With no goal onsets and
        no key-downs all three scores are 1.0; silence against any goal onset scores recall 0.
    """
    missed, wrong, n_goal = onset_errors(key_states, goals, tolerance_steps)
    tp = n_goal - len(missed)
    fp, fn = len(wrong), len(missed)
    precision = tp / (tp + fp) if tp + fp else 1.0
    recall = tp / (tp + fn) if tp + fn else 1.0
    f1 = 2 * tp / (2 * tp + fp + fn) if (2 * tp + fp + fn) else 1.0
    return {"precision": float(precision), "recall": float(recall), "f1": float(f1),
            "tp": int(tp), "fp": fp, "fn": fn, "n_goal": int(n_goal)}


def onset_f1_bound(key_states: np.ndarray, goals: np.ndarray, n_goal: int,
                   tolerance_steps: int = ONSET_TOLERANCE_STEPS) -> float:
    """The highest note-onset F1 an episode can still reach after its first steps.

    :func:`onset_errors`' matching is greedy in time order, so a goal onset whose tolerance has
    passed is missed, and a key-down whose reach has passed is wrong, whatever the later steps
    play. Counting only those, with every goal onset still ahead hit, bounds the final F1.

    Args:
        key_states: (k, 88) key activations of the steps played so far.
        goals: (k, 88) or (k, 89) the goal of those steps.
        n_goal: goal onsets of the whole episode.
        tolerance_steps: as in :func:`onset_f1`.

    Returns:
        an upper bound of the whole episode's onset F1 (1.0 while nothing is settled).
    """
    done = len(key_states)
    missed, wrong, _ = onset_errors(key_states, goals, tolerance_steps)
    fn = int((missed[:, 0] + tolerance_steps < done).sum())
    fp = int((wrong[:, 0] + tolerance_steps < done).sum())
    tp = n_goal - fn
    return 2 * tp / (2 * tp + fp + fn) if (2 * tp + fp + fn) else 1.0


def onset_errors(key_states: np.ndarray, goals: np.ndarray,
                 tolerance_steps: int = ONSET_TOLERANCE_STEPS
                 ) -> tuple[np.ndarray, np.ndarray, int]:
    """The matching behind :func:`onset_f1`: which goal onsets were missed, which key-downs wrong.

    Returns:
        (missed goal onsets (n, 2) [step, key], wrong key-down onsets (m, 2) [step, key], the
        number of goal onsets).
    """
    pred, true = _keys(key_states), _keys(goals)
    if len(pred) != len(true):
        raise ValueError(f"key_states has {len(pred)} steps, goals {len(true)}")
    goal_on, key_on = _onsets(true), _onsets(pred)
    hit = np.zeros(len(goal_on), dtype=bool)
    used = np.zeros(len(key_on), dtype=bool)
    for key in np.unique(goal_on[:, 1]) if len(goal_on) else []:
        g_idx = np.nonzero(goal_on[:, 1] == key)[0]
        k_idx = np.nonzero(key_on[:, 1] == key)[0]
        # Greedy in time order: each goal onset takes the earliest unused key-down in reach;
        # both lists are sorted, so this is the maximum matching for interval tolerances.
        j = 0
        for gi in g_idx:
            s = goal_on[gi, 0]
            while j < len(k_idx) and key_on[k_idx[j], 0] < s - tolerance_steps:
                j += 1
            if j < len(k_idx) and key_on[k_idx[j], 0] <= s + tolerance_steps:
                used[k_idx[j]] = True
                hit[gi] = True
                j += 1
    return goal_on[~hit], key_on[~used], int(len(goal_on))


def coverage(key_states: np.ndarray, goals: np.ndarray) -> float:
    """Key-down coverage of the goal: the fraction of goal-on (step, key) pairs with the key down.

    Args:
        key_states: (T, 88) key activations after each step.
        goals: (T, 88) or (T, 89) goal keys per step (the sustain column is ignored).

    Returns:
        a float in [0, 1]; 1.0 when the goal has no key on.
    """
    pred, true = _keys(key_states), _keys(goals)
    if len(pred) != len(true):
        raise ValueError(f"key_states has {len(pred)} steps, goals {len(true)}")
    on = int(true.sum())
    return float((pred & true).sum() / on) if on else 1.0


# Where a goal-on (step, key) pair's key-down time went, in the order :func:`coverage_losses`
# assigns them: the key down (the coverage), then what the plan did not command, then what
# the physics did not follow.
PLAN_CAUSES = (
    "unfingered",    # no finger of the fingering or the plan ever takes the note
    "unplanned",     # the fingering takes it, the plan never presses it (dropped as unreachable)
    "plan_let_go",   # the plan's press of the note has ended (release timing, a hold cut)
    "plan_gap",      # the plan presses the note later, or again, but not at this step
)
PHYSICS_CAUSES = (
    "key_missed",    # commanded, but the key never goes down during the note
    "key_late",      # commanded, the key not down yet (the press still travelling)
    "key_let_go",    # commanded, the key already back up for the rest of the note
    "key_bounced",   # commanded, the key up between two of its down steps
)
COVERAGE_CAUSES = ("down", *PLAN_CAUSES, *PHYSICS_CAUSES)


def note_runs(on: np.ndarray) -> list[tuple[int, int]]:
    """(start, end) of each run of True in a (T,) bool array: one key's notes (end exclusive)."""
    d = np.diff(np.concatenate([[0], np.asarray(on, dtype=np.int8), [0]]))
    return list(zip(np.flatnonzero(d == 1).tolist(), np.flatnonzero(d == -1).tolist(),
                    strict=True))


def schedule_keys(key_of_finger: np.ndarray) -> np.ndarray:
    """(T, 10) key index per finger (-1: none) -> (T, 88) bool, the keys some finger takes."""
    kof = np.asarray(key_of_finger)
    out = np.zeros((len(kof), NUM_KEYS), dtype=bool)
    t, f = np.nonzero(kof >= 0)
    out[t, kof[t, f]] = True
    return out


def coverage_losses(key_states: np.ndarray, goals: np.ndarray, fingered: np.ndarray,
                    planned: np.ndarray) -> dict[str, float]:
    """Where the goal's key-down time goes: each goal-on (step, key) pair by its cause.

    A goal note is a run of goal-on steps of one key. A pair with the key down counts as
    ``down`` (a key still travelling back up after the plan let go included: it sounds).
    One with the key up is the plan's where the plan does not command that key at that step
    (``unfingered`` / ``unplanned`` where it commands it at no step of the note, else
    ``plan_let_go`` after the note's last commanded step and ``plan_gap`` before or between),
    and the physics' where it does (``key_missed`` if the key never goes down during the note,
    else ``key_late`` / ``key_let_go`` / ``key_bounced``: before its first, after its last, or
    between down steps).

    Args:
        key_states: (T, 88) key activations after each step.
        goals: (T, 88) or (T, 89) goal keys per step (the sustain column is ignored).
        fingered: (T, 88) bool, the keys the fingering gives a finger at each step.
        planned: (T, 88) bool, the keys the plan's press schedule commands at each step.

    Returns:
        {cause: fraction of the goal-on pairs} for every :data:`COVERAGE_CAUSES` (summing to 1;
        all 0 but ``down`` = 1.0 when the goal has no key on).
    """
    pred, true = _keys(key_states), _keys(goals)
    fingered, planned = np.asarray(fingered, dtype=bool), np.asarray(planned, dtype=bool)
    if not len(pred) == len(true) == len(fingered) == len(planned):
        raise ValueError(f"key_states, goals, fingered and planned have {len(pred)}, "
                         f"{len(true)}, {len(fingered)} and {len(planned)} steps")
    counts = dict.fromkeys(COVERAGE_CAUSES, 0)
    on = int(true.sum())
    if not on:
        return {c: float(c == "down") for c in COVERAGE_CAUSES}
    for key in np.flatnonzero(true.any(axis=0)):
        for s, e in note_runs(true[:, key]):
            down, plan = pred[s:e, key], planned[s:e, key]
            counts["down"] += int(down.sum())
            up_plan = ~down & ~plan  # up, and the plan not commanding the key
            if not plan.any():
                cause = "unplanned" if fingered[s:e, key].any() else "unfingered"
                counts[cause] += int(up_plan.sum())
            else:
                steps = np.flatnonzero(up_plan)
                late = steps > np.flatnonzero(plan)[-1]
                counts["plan_let_go"] += int(late.sum())
                counts["plan_gap"] += int((~late).sum())
            steps = np.flatnonzero(~down & plan)  # up while commanded
            if not len(steps):
                continue
            if not down.any():
                counts["key_missed"] += len(steps)
                continue
            first, last = np.flatnonzero(down)[[0, -1]]
            counts["key_late"] += int((steps < first).sum())
            counts["key_let_go"] += int((steps > last).sum())
            counts["key_bounced"] += int(((steps > first) & (steps < last)).sum())
    return {c: round(n / on, 4) for c, n in counts.items()}


def lost_to(causes: dict[str, float]) -> tuple[float, float]:
    """(plan, physics): the goal's key-down time the plan did not command (fingering and plan
    causes) and the time the physics did not follow (the ``key_*`` causes), from
    :func:`coverage_losses`'s fractions."""
    plan = sum(causes[c] for c in PLAN_CAUSES)
    physics = sum(causes[c] for c in PHYSICS_CAUSES)
    return round(plan, 4), round(physics, 4)
