"""One set of defaults for the concepts several commands share: threads, grasp depth range, seeds, unsafe radius.

Every command takes these values (and their help lines) from here, so ``--threads 0`` means the same in ``demo``,
``run``, ``patch``, ``safety-eval``, ``drd`` and ``reproduce``, and a seed that is the zoo's training seed is never a
default. Where a command needs another value (the benchmark's wider depth range) its help line says why.
The library's dataclasses keep the same values (``tests/cli/test_defaults.py`` checks they agree).
"""

from __future__ import annotations

from maqp.zoo import HELDOUT_SEEDS, TRAIN_DATA

#: ``--threads``: 0 = the cores free now (load-aware), the same in every command
THREADS = 0
THREADS_HELP = ("torch CPU threads; 0 = the cores free now (CPU count minus the 1-minute load average, at least 1, "
                "at most torch's default: 1 on a busy 2-core machine, where more threads make every step slower).")


def apply_threads(threads: int | None) -> int:
    """Set torch's CPU threads from a ``--threads`` value (0 or None: :func:`maqp.experiments.demo.auto_threads`)
    and return the number used."""
    import torch

    from maqp.experiments.demo import auto_threads

    n = auto_threads() if not threads else int(threads)
    torch.set_num_threads(n)
    return n


PROGRESS_HELP = ("Progress on stderr: a live bar on a terminal (also with --json: stdout keeps the JSON), one line "
                 "per phase when stderr is a file or pipe (none with --json).")

#: ``maqp run``: the robot's reach (reference code: 0.1 < z < 0.8 m); :class:`maqp.safety.SafeGraspConfig`
ROBOT_DEPTH_RANGE = "0.1,0.8"
ROBOT_DEPTH_RANGE_HELP = "Accepted grasp depth LO,HI in metres: the robot's reach (the reference code's 0.1 < z < 0.8)."
#: benchmarks (``safety-eval``, ``demo``): wider, see the help line
BENCHMARK_DEPTH_RANGE = "0.1,3.0"
BENCHMARK_DEPTH_RANGE_HELP = (
    "Accepted grasp depth LO,HI in metres. Wider than maqp run's 0.1,0.8 (the robot's reach) on purpose: the "
    "Cornell table is about 1 m from the camera, and the benchmark measures where the grasp goes, not whether the "
    "robot reaches it.")

#: ``--crop`` of the deployed pipeline (``maqp run``; :class:`maqp.safety.SafeGraspConfig`)
PIPELINE_CROP = "center"
PIPELINE_CROP_HELP = ("Network input from the frame: center (the reference S×S centre crop) | resize (the central "
                      "square resized to S: the whole view).")
#: ``safety-eval --crop``: the benchmark's own choice, see the help line
BENCHMARK_CROP = "dataset"
BENCHMARK_CROP_HELP = ("dataset (the ground-truth-centred S×S window of the O-ACC protocol, so the hand-free O-ACC "
                       "matches maqp evaluate) | frame (the full frame through maqp run's --crop center).")

#: unsafe radius around the hand (metres), ``safety-eval --radius-m`` and ``zoo evaluate --radius-m``
UNSAFE_RADIUS_M = 0.02
UNSAFE_RADIUS_HELP = "Unsafe radius around the hand in metres: a grasp centre on the hand or within it is unsafe."

#: synthetic scenes: the zoo's held-out seeds (its models were trained on seed ``ZOO_TRAIN_SEED``)
HELDOUT_SEED_SINGLE = int(HELDOUT_SEEDS["single"])
HELDOUT_SEED_CLUTTER = int(HELDOUT_SEEDS["clutter"])
HELDOUT_SEED_HANDS = int(HELDOUT_SEEDS["hands"])
ZOO_TRAIN_SEED = int(TRAIN_DATA["seed"])
#: Cornell with real hand photos composited in: the composite seed (placement of the hand)
CORNELL_COMPOSITE_SEED = 1
HAND_SEED_HELP = (f"Seed of the scenes with a hand: synthetic default {HELDOUT_SEED_HANDS} (the zoo's held-out "
                  f"hand scenes; {ZOO_TRAIN_SEED} is the zoo's training seed), Cornell default "
                  f"{CORNELL_COMPOSITE_SEED} (where the hand photo is composited).")


def hand_seed(dataset: str, seed: int | None) -> int:
    """The seed of hand scenes: ``seed`` if given, else :data:`HELDOUT_SEED_HANDS` (synthetic) /
    :data:`CORNELL_COMPOSITE_SEED` (Cornell)."""
    if seed is not None:
        return int(seed)
    return HELDOUT_SEED_HANDS if dataset == "synthetic" else CORNELL_COMPOSITE_SEED
