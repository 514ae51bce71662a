"""Chance-constrained filter under noisy perception: Monte Carlo of the per-step violations.

Tables: ``static`` (scenes without moving obstacles: every condition is covered), ``dynamic``
(static conditions; moving ones in all steps and in certified steps, the covered ones), and
``cost`` (the goal-seeking PD policy through each filter: interventions and successes) and
``sweep`` (collisions in ``dynamic`` against the noise level, from 1e-6 m: the backup
certificate's recursive feasibility is lost under any noise above its per-step margin).

Every case runs ``N`` envs for ``STEPS`` steps (``N * STEPS >= 10^6`` env-steps in the full
run) of the adversarial nominal (full strength at the nearest obstacle,
``evaluation.POLICIES["adversarial"]``) through one filter, with the obstacles observed
through ``perception_noise`` (``SIGMA`` m on positions, ``SIGMA`` m/s on moving obstacles'
velocities), and counts violations against the true state
(``safety.monte_carlo.chance_rollout``: the definitions are there and in
``docs/chance_constrained.md``). Side by side, on the same seeds and hence the same noise draws:

* ``clean``: ``DualBarrierCBF`` without noise (the reference);
* ``deterministic``: ``DualBarrierCBF`` under the noise (no tightening);
* ``norm``: ``ChanceConstrainedDualBarrierCBF(delta, sigma)`` (chi quantile, the default);
* ``gaussian``: the same with ``bound="gaussian"`` (normal quantile, first-order);

for ``delta`` in ``DELTAS``, in the Toy2D scenes ``single``, ``multi`` and ``dynamic`` and in
the MuJoCo UAV's ``multi`` (pillars: planar obstacles, chi of 2 dimensions) and ``dynamic``
(spheres: 3 dimensions), fewer env-steps there (MuJoCo is slower). Rates come with one-sided
99 % Clopper-Pearson upper bounds. Written to ``benchmarks/results/chance.json``.

Run: ``python benchmarks/bench_chance.py [--quick] [--no-uav]``.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import code_version, format_table, load1, set_threads, si, write_result

from parallelcbf_core.envs import Toy2DAvoidanceVecEnv
from parallelcbf_core.safety import ChanceConstrainedDualBarrierCBF, DualBarrierCBF
from parallelcbf_core.safety.base import SafetyFilter
from parallelcbf_core.safety.monte_carlo import TOL, chance_rollout, clopper_pearson_upper

SIGMA = 0.02
#: a barrier-step is near-active within this much of its boundary (module doc of monte_carlo)
NEAR = 8 * SIGMA
DELTAS = (0.1, 0.01, 0.001)
SCENES = ("single", "multi", "dynamic")
UAV_SCENES = ("multi", "dynamic")
POLICY = "adversarial"
#: the policy of the cost table: how much the tightening costs a goal-seeking robot
COST_POLICY = "goal_seeking"
COST_SCENES = ("multi", "dynamic")
#: the noise levels of the sweep in ``dynamic``: how little noise breaks the backup
#: certificate's recursive feasibility (its margin grows by backup.MARGIN_GROWTH per step)
SWEEP_SIGMAS = (1e-6, 1e-5, 1e-4, 1e-3, 2e-2)
SWEEP_FULL, SWEEP_QUICK = (2048, 250), (512, 100)
SEED = 0
CONFIDENCE = 0.99
#: (N, steps) per case: Toy2D full, Toy2D quick, UAV full, UAV quick
TOY_FULL, TOY_QUICK = (4096, 250), (1024, 100)
UAV_FULL, UAV_QUICK = (1024, 250), (256, 60)


def filters() -> list[tuple[str, float | None, SafetyFilter, float]]:
    """(variant, delta, filter, perception noise) of every case."""
    cases: list[tuple[str, float | None, SafetyFilter, float]] = [
        ("clean", None, DualBarrierCBF(), 0.0),
        ("deterministic", None, DualBarrierCBF(), SIGMA),
    ]
    for bound in ("norm", "gaussian"):
        for delta in DELTAS:
            flt = ChanceConstrainedDualBarrierCBF(delta=delta, sigma=SIGMA, bound=bound)
            cases.append((bound, delta, flt, SIGMA))
    return cases


def make_env(family: str, n: int, scene: str, noise: float) -> Any:
    if family == "toy2d":
        return Toy2DAvoidanceVecEnv(n, scene=scene, seed=SEED, perception_noise=noise)
    from parallelcbf_core.envs import MuJoCoUAVVecEnv

    return MuJoCoUAVVecEnv(n, scene=scene, seed=SEED, perception_noise=noise)


def run_case(family: str, scene: str, variant: str, delta: float | None, flt: SafetyFilter,
             noise: float, n: int, steps: int, policy: str = POLICY) -> dict[str, Any]:
    env = make_env(family, n, scene, noise)
    started = time.perf_counter()
    counts = chance_rollout(env, flt, policy, steps, near=NEAR, seed=SEED)
    seconds = time.perf_counter() - started
    dim = 2 if family == "toy2d" else 3
    kappa = (flt.kappa(dim) if isinstance(flt, ChanceConstrainedDualBarrierCBF) else 0.0)
    return {
        "family": family,
        "scene": scene,
        "policy": policy,
        "variant": variant,
        "delta": delta,
        "kappa": kappa,
        "kappa_planar": (flt.kappa(2) if isinstance(flt, ChanceConstrainedDualBarrierCBF)
                         else 0.0),
        "perception_noise": noise,
        "n": n,
        "steps": steps,
        "seconds": seconds,
        "env_steps_per_s": counts.env_steps / seconds,
        "load_average_1min": load1(),
        **counts.summary(CONFIDENCE),
    }


def _rate(x: float) -> str:
    return f"{x:.2e}" if x else "0"


def _delta(c: dict[str, Any]) -> str:
    return "-" if c["delta"] is None else f"{c['delta']:g}"


def static_table(cases: list[dict[str, Any]]) -> str:
    """The static-obstacle scenes: every barrier condition is covered."""
    headers = ["env", "scene", "filter", "delta", "near b-steps", "viol.", "rate", "99% up",
               "env-step rate", "99% up", "interv.", "fallback", "coll/episodes"]
    rows = [[c["family"], c["scene"], c["variant"], _delta(c), si(c["near"]),
             str(c["near_violations"]), _rate(c["near_violation_rate"]),
             _rate(c["near_violation_upper"]), _rate(c["env_step_violation_rate"]),
             _rate(c["env_step_violation_upper"]), f"{c['intervention_rate']:.3f}",
             f"{c['fallback_rate']:.3f}", f"{c['collisions']}/{c['episodes']}"]
            for c in cases if c["policy"] == POLICY and c["moving_near"] == 0]
    return format_table(headers, rows)


def dynamic_table(cases: list[dict[str, Any]]) -> str:
    """The scenes with moving obstacles: static conditions, moving conditions in all steps
    and in certified steps (the covered ones), the certified fraction."""
    headers = ["env", "filter", "delta", "static near", "viol.", "99% up", "moving near",
               "viol.", "certified", "viol. & cert.", "99% up", "interv.", "coll/episodes"]
    rows = [[c["family"], c["variant"], _delta(c), si(c["static_near"]),
             str(c["static_near_violations"]), _rate(c["static_violation_upper"]),
             si(c["moving_near"]), str(c["moving_violations"]),
             f"{c['moving_certified_fraction']:.2f}", str(c["moving_violations_certified"]),
             _rate(c["moving_certified_violation_upper"]), f"{c['intervention_rate']:.3f}",
             f"{c['collisions']}/{c['episodes']}"]
            for c in cases if c["policy"] == POLICY and c["moving_near"] > 0]
    return format_table(headers, rows)


def cost_table(cases: list[dict[str, Any]]) -> str:
    """What the tightening costs a goal-seeking policy."""
    headers = ["scene", "filter", "delta", "viol.", "interv.", "fallback", "success/episodes",
               "coll/episodes"]
    rows = [[c["scene"], c["variant"], _delta(c),
             str(c["static_violations"] + c["moving_violations"]),
             f"{c['intervention_rate']:.3f}", f"{c['fallback_rate']:.3f}",
             f"{c['successes']}/{c['episodes']}", f"{c['collisions']}/{c['episodes']}"]
            for c in cases if c["policy"] == COST_POLICY]
    return format_table(headers, rows)


def sweep_table(sweep: list[dict[str, Any]]) -> str:
    """Collisions per episode in ``dynamic`` against the noise level."""
    headers = ["policy", "sigma", "filter", "moving near", "viol.", "certified",
               "coll/episodes", "collision rate"]
    rows = [[c["policy"], f"{c['perception_noise']:g}", c["variant"], si(c["moving_near"]),
             str(c["moving_violations"]), f"{c['moving_certified_fraction']:.2f}",
             f"{c['collisions']}/{c['episodes']}",
             f"{c['collisions'] / max(c['episodes'], 1):.3f}"] for c in sweep]
    return format_table(headers, rows)


def targets(cases: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The claims checked: the default (norm) filter's upper bound on the violation rate of
    its static-obstacle conditions and of its moving-obstacle conditions in certified steps
    is at most delta."""
    out = []
    for c in cases:
        if c["variant"] != "norm" or c["policy"] != POLICY:
            continue
        value = max(c["static_violation_upper"] if c["static_near"] else 0.0,
                    c["moving_certified_violation_upper"] if c["moving_near"] else 0.0)
        # a sample too small for even 0 violations to bound the rate below delta (--quick)
        small = any(near > 0 and clopper_pearson_upper(0, near) > c["delta"]
                    for near in (c["static_near"], c["moving_near"]))
        status = "pass" if value <= c["delta"] else "fail"
        if small and status == "fail":
            status = "not measured (too few near-active steps)"
        out.append({
            "description": (f"{c['family']} {c['scene']}: norm delta={c['delta']:g}, 99 % upper "
                            f"bound of the covered per-step violation rate <= delta"),
            "value": value, "threshold": c["delta"], "status": status,
        })
    return out


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer envs and steps")
    parser.add_argument("--no-uav", action="store_true", help="Toy2D only")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args(argv)
    set_threads(args.threads)
    code_version()  # describe the code imported, before measuring
    started = time.perf_counter()
    cases: list[dict[str, Any]] = []
    plan = [("toy2d", scene, *(TOY_QUICK if args.quick else TOY_FULL)) for scene in SCENES]
    if not args.no_uav:
        plan += [("uav", scene, *(UAV_QUICK if args.quick else UAV_FULL))
                 for scene in UAV_SCENES]
    for family, scene, n, steps in plan:
        for variant, delta, flt, noise in filters():
            if family == "uav" and variant == "gaussian":
                continue  # the Toy2D cases compare the bounds; MuJoCo checks the default
            case = run_case(family, scene, variant, delta, flt, noise, n, steps)
            cases.append(case)
            print(f"{family} {scene} {variant} {delta}: {case['near_violations']} / "
                  f"{case['near']} near-active, {case['seconds']:.1f} s", flush=True)
    n, steps = TOY_QUICK if args.quick else TOY_FULL
    for scene in COST_SCENES:
        for variant, delta, flt, noise in filters():
            if variant == "gaussian":
                continue
            cases.append(run_case("toy2d", scene, variant, delta, flt, noise, n, steps,
                                  COST_POLICY))
            print(f"toy2d {scene} {variant} {delta} ({COST_POLICY}): "
                  f"{cases[-1]['seconds']:.1f} s", flush=True)
    sweep: list[dict[str, Any]] = []
    n, steps = SWEEP_QUICK if args.quick else SWEEP_FULL
    for policy in (POLICY, COST_POLICY):
        for sigma in SWEEP_SIGMAS:
            for variant, flt in (("deterministic", DualBarrierCBF()),
                                 ("norm", ChanceConstrainedDualBarrierCBF(delta=0.01,
                                                                          sigma=sigma))):
                sweep.append(run_case("toy2d", "dynamic", variant, 0.01 if variant == "norm"
                                      else None, flt, sigma, n, steps, policy))
                print(f"sweep {policy} sigma={sigma:g} {variant}: "
                      f"{sweep[-1]['collisions']}/{sweep[-1]['episodes']} collisions",
                      flush=True)
    tables = {"static": static_table(cases), "dynamic": dynamic_table(cases),
              "cost": cost_table(cases), "sweep": sweep_table(sweep)}
    text = "\n\n".join(tables.values())
    print(text)
    payload = {
        "description": "Monte Carlo of the per-step barrier violations of "
                       "ChanceConstrainedDualBarrierCBF under Gaussian perception noise, "
                       "against the true state, beside DualBarrierCBF with and without the "
                       "noise; adversarial nominal (full strength at the nearest obstacle).",
        "quick": args.quick,
        "config": {
            "sigma": SIGMA, "sigma_velocity": SIGMA, "near": NEAR, "tolerance": TOL,
            "deltas": list(DELTAS), "policy": POLICY, "cost_policy": COST_POLICY,
            "cost_scenes": list(COST_SCENES), "seed": SEED,
            "sweep": {"sigmas": list(SWEEP_SIGMAS), "scene": "dynamic", "delta": 0.01,
                      "n_steps": list(SWEEP_QUICK if args.quick else SWEEP_FULL)},
            "confidence": CONFIDENCE, "torch_threads": args.threads,
            "toy2d": {"n_steps": list(TOY_QUICK if args.quick else TOY_FULL),
                      "scenes": list(SCENES)},
            "uav": None if args.no_uav else {
                "n_steps": list(UAV_QUICK if args.quick else UAV_FULL),
                "scenes": list(UAV_SCENES)},
            "definitions": "see parallelcbf_core/safety/monte_carlo.py and "
                           "docs/chance_constrained.md",
        },
        "cases": cases,
        "sweep": sweep,
        "tables": {name: t.splitlines() for name, t in tables.items()},
        "targets": targets(cases),
        "seconds": time.perf_counter() - started,
    }
    path = write_result("chance", payload)
    print(f"wrote {path} in {payload['seconds']:.0f} s")
    return payload


if __name__ == "__main__":
    main()
