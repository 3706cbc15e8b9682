"""Learned bases against hand-made ones, on held-out simulated frames.

Simulates three 10 x 10 BR2 sets: training (seed 1), held-out (seed 2, pressures between the training grid's,
new noise) and a second arm (stiffness falling towards the tip, seed 3, the held-out pressures). Learns a basis
with every method for ``--dims`` functions per strain on the training set (and ``bilevel`` once more with
vector functions shared across strains) (``tracker`` with the simulator's true
``X_mag_cam`` / ``X_tip_sen``; ``supervised`` and ``pca`` from its true strains), reconstructs both test sets
with each learned and each hand-made basis, and writes the mean tip error against the truth, with the time each
learning took, to ``OUT/learn_basis.md`` and ``OUT/learn_basis.json``. A last measurement splits one optimiser
step of ``bilevel`` into its solves and their adjoint (warm, 20-frame chunks).

    python benchmarks/learn_basis_benchmark.py --out bench-learn
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import softshape_jax as ss
from softshape_jax.learning import (
    Chunk,
    LearnConfig,
    dictionary_gram,
    initial_raw,
    learn_basis,
    learned_basis,
    save_learned,
    solved_loss,
    solved_loss_and_gradient,
)
from softshape_jax.reconstruction import make_problem
from softshape_jax.simulation import RigConfig, truth_tip_poses

HAND_MADE = {2: ["pwc2", "poly1"], 3: ["pwc3", "poly2"]}
METHODS = ["bilevel", "joint", "tracker", "supervised", "pca"]


def tip_error(dataset, basis, truth_path: Path) -> float:
    result = ss.reconstruct(dataset, basis, progress=False)
    truth = truth_tip_poses(truth_path, dataset.frame_ids)
    return float(np.mean(np.linalg.norm(np.asarray(result.tip_pose)[:, :3, 3] - truth[:, :3, 3], axis=1)))


def step_split(dataset, dim: int, repeats: int = 5) -> dict:
    """Warm seconds of one 20-frame chunk's solves alone and with the gradient (the bilevel step's work)."""
    arm = dataset.arm
    learned = LearnConfig(dim=dim)
    layout = ss.learning.BasisLayout(dim, len(arm.strains))
    gram = jnp.asarray(dictionary_gram(layout.dictionary, layout.size, arm.length_mm))
    raw = jnp.asarray(initial_raw(arm, layout))
    problem, frames = make_problem(dataset, learned_basis(arm, raw, layout, gram), learned.reconstruct)
    size = learned.chunk_frames
    starts = jnp.asarray(ss.reconstruct(dataset, learned_basis(arm, raw, layout, gram),
                                        progress=False).coefficients[:size])
    chunk = Chunk(problem.model, problem.options, jnp.sqrt(learned.reconstruct.strain_prior),
                  jax.tree_util.tree_map(lambda x: jnp.asarray(x[:size]), frames), jnp.ones(size),
                  jnp.broadcast_to(jnp.eye(4), (size, 4, 4)))
    settings = dict(layout=layout, loss="linear", target="cost")
    times = {}
    for name, program in (("solve", solved_loss), ("solve_and_gradient", solved_loss_and_gradient)):
        jax.block_until_ready(program(raw, raw, starts, chunk, gram, 100, **settings))
        start = time.perf_counter()
        for _ in range(repeats):
            jax.block_until_ready(program(raw, raw, starts, chunk, gram, 100, **settings))
        times[name] = (time.perf_counter() - start) / repeats
    return times


def _seconds_to(history: list[dict], target: float) -> float | None:
    """Seconds after the first evaluation until the training loss first reaches ``target`` (None: never)."""
    for entry in history:
        if entry["train"] <= target:
            return entry["seconds"] - history[0]["seconds"]
    return None


def race(rows: list[dict]) -> list[str]:
    """Bilevel against joint: the wall time each takes (after its first evaluation) to reach the other's best
    training loss."""
    lines = []
    for dim in sorted({row["dim"] for row in rows}):
        runs = {row["basis"]: row for row in rows if row["dim"] == dim and row.get("history")}
        if {"learned (bilevel)", "learned (joint)"} <= set(runs):
            bilevel, joint = runs["learned (bilevel)"], runs["learned (joint)"]
            best = {name: min(h["train"] for h in run["history"]) for name, run in (("bilevel", bilevel),
                                                                                     ("joint", joint))}
            to_joint = _seconds_to(bilevel["history"], best["joint"])
            to_bilevel = _seconds_to(joint["history"], best["bilevel"])
            lines.append(f"k = {dim}: bilevel reaches joint's best training loss {best['joint']:.4g} after "
                         f"{to_joint if to_joint is None else f'{to_joint:.1f} s'}; joint reaches bilevel's "
                         f"{best['bilevel']:.4g} "
                         + (f"after {to_bilevel:.1f} s." if to_bilevel is not None else
                            f"never in {len(joint['history']) - 1} steps "
                            f"({joint['history'][-1]['seconds'] - joint['history'][0]['seconds']:.1f} s)."))
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="bench-learn", help="folder for the data, bases and tables")
    parser.add_argument("--dims", default="2,3", help="comma-separated functions per strain")
    parser.add_argument("--methods", default=",".join(METHODS), help="comma-separated methods")
    args = parser.parse_args()
    out = Path(args.out)
    sets = {"train": RigConfig(seed=1),
            "held_out": RigConfig(seed=2, bend_psi=(1.25, 23.75), twist_psi=(1.0, 19.0)),
            "second_arm": RigConfig(seed=3, bend_psi=(1.25, 23.75), twist_psi=(1.0, 19.0), profile="falling")}
    for name, config in sets.items():
        if not (out / name / "dataset.json").exists():
            ss.simulate(out / name, config)
    data = {name: ss.load_dataset(out / name) for name in sets}
    tests = ["held_out", "second_arm"]
    rows = []
    for dim in (int(d) for d in args.dims.split(",")):
        for name in HAND_MADE.get(dim, []):
            errors = {t: tip_error(data[t], name, out / t / "truth.json") for t in tests}
            rows.append({"dim": dim, "basis": name, **errors, "seconds": None, "loss": None, "steps": None})
            print(rows[-1], flush=True)
        for index, method in enumerate(args.methods.split(",")):
            extra = {"truths": [out / "train" / "truth.json"]} if method in ("supervised", "pca") else {}
            if method == "tracker":
                extra = {"calibrations": [out / "train" / "truth.json"]}
            if index and method in ("joint", "tracker"):  # compile its programs first: steps are timed warm
                learn_basis([data["train"]], LearnConfig(dim=dim, method=method, max_steps=1, progress=False),
                            **extra)
            learned = learn_basis([data["train"]], LearnConfig(dim=dim, method=method, progress=False), **extra)
            path = save_learned(out / f"{method}{dim}.json", learned)
            errors = {t: tip_error(data[t], str(path), out / t / "truth.json") for t in tests}
            rows.append({"dim": dim, "basis": f"learned ({method})", **errors,
                         "seconds": learned.about["seconds"], "loss": learned.about["final"],
                         "steps": learned.about["steps"], "integration": learned.about["integration"],
                         "history": learned.history})
            print({k: v for k, v in rows[-1].items() if k != "history"}, flush=True)
        if "bilevel" in args.methods.split(","):  # the other coupling, same number of coefficients
            learned = learn_basis([data["train"]], LearnConfig(dim=dim, coupling="shared", progress=False))
            path = save_learned(out / f"bilevel_shared{dim}.json", learned)
            errors = {t: tip_error(data[t], str(path), out / t / "truth.json") for t in tests}
            rows.append({"dim": dim, "basis": "learned (bilevel, shared)", **errors,
                         "seconds": learned.about["seconds"], "loss": learned.about["final"],
                         "steps": learned.about["steps"], "integration": learned.about["integration"]})
            print(rows[-1], flush=True)
    for dim in {row["dim"] for row in rows}:
        curves = {row["basis"]: row["history"] for row in rows if row["dim"] == dim and row.get("history")
                  and len(row["history"]) > 1}
        if curves:
            ss.evaluation.learning_curve(curves, out / f"learning_curve_k{dim}.png", title=f"k = {dim} per strain")
        if (out / f"bilevel{dim}.json").exists():
            bases = {"learned (bilevel)": ss.load_basis(out / f"bilevel{dim}.json", data["train"].arm),
                     **{name: ss.basis(name, data["train"].arm) for name in HAND_MADE.get(dim, [])}}
            ss.evaluation.basis_functions(bases, out / f"functions_k{dim}.png")
    split = step_split(data["train"], 2)
    (out / "learn_basis.json").write_text(json.dumps({"rows": rows, "step_split_s": split}, indent=1))
    lines = ["| k per strain | basis | held-out mean tip error (mm) | second arm (mm) | learning time (s) | "
             "steps | final training / validation loss |", "|---|---|---|---|---|---|---|"]
    for row in rows:
        loss = row["loss"]
        final = f"{loss['train']:.4g} / {loss['validation']:.4g}" if loss and loss["validation"] else ""
        seconds = f"{row['seconds']['total']:.0f}" if row["seconds"] else ""
        lines.append(f"| {row['dim']} | {row['basis']} | {row['held_out']:.3f} | {row['second_arm']:.3f} | "
                     f"{seconds} | {row['steps'] if row['steps'] is not None else ''} | {final} |")
    lines.append("")
    lines.append(f"One bilevel step, per warm 20-frame chunk (k = 2): solves {split['solve'] * 1e3:.0f} ms, solves "
                 f"and gradient {split['solve_and_gradient'] * 1e3:.0f} ms.")
    lines += race(rows)
    (out / "learn_basis.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
