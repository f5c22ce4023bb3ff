"""The two-control minimiser checked against a brute force (topologies.md): the kernel's
controls replayed step by step, and the admissible set searched densely at every step."""

from __future__ import annotations

import numpy as np

from hessdsl.model.evaluate import evaluate
from hessdsl.solve.designs import subset
from hessdsl.solve.pmp import drive_for, limit_arrays, simulate


def nested_brute_force(study, values: dict[str, float], steps: int | None, inner_span: float
                       ) -> tuple[int, int, object, object]:
    """Replay the design at sweep ``values`` over ``steps`` steps (None: every step): at each,
    the kernel's choice must be admissible (every limit checked by the compiled ``values``),
    and no point of a grid over the outer control's interval × [-inner_span, inner_span]
    (refined around its best) may have a lower rate. Returns (steps where a grid point was
    lower, steps where the inner control moved more than 1 W, the design's group and its
    simulation with traces)."""
    batch = study.batches()[0].group
    at = [i for i, pt in enumerate(batch.value_points)
          if all(pt[k] == v for k, v in values.items())]
    part = subset(batch, np.array(at))
    drive = drive_for(part, study.cycle.intervals, study.cycle.samples.distance_m)
    sim = simulate(part, drive, "energy", keep_traces=True)
    fn, args, outs = part.functions, part.split["args"], part.split["outputs"]
    outer, inner = part.contract.controls
    name1, name2 = (c.rsplit(".", 1)[1] for c in part.contract.controls)
    constraints = part.split["constraints"]
    env = {k: (float(np.asarray(v)[0]) if isinstance(v, np.ndarray) else v)
           for k, v in part.params.items()}
    limits = limit_arrays(part, part.params, constraints, 1)[:, :, 0]
    for s in part.split["states"]:
        env[s] = float(evaluate(part.flat.variables[s].start, env))

    def call(name, e):
        return fn[name](*[e[a] for a in args[name]])

    def rate_where_admissible(u1, u2):
        e = dict(env)
        e[outer], e[inner] = u1, u2
        ok = np.ones(np.broadcast_shapes(np.shape(u1), np.shape(u2)), dtype=bool)
        for suffix in ("", "_outer"):
            for c in constraints:
                e[c["control"]] = u1 if c["outer"] else u2
            found = dict(zip(outs["values" + suffix], call("values" + suffix, e), strict=True))
            for i in range(len(constraints)):
                if f"value#{i}" in found:
                    y, (b0, b1) = found[f"value#{i}"], limits[i]
                    slack = 1e-7 * (1 + np.abs(np.where(np.isfinite([b0, b1]), [b0, b1], 0)))
                    ok &= (y >= b0 - slack[0]) & (y <= b1 + slack[1])
        with np.errstate(all="ignore"):
            return np.where(ok, call("rate_energy", e)[0], np.inf)

    worse = moved = 0
    for k in range(len(drive.dt) if steps is None else steps):
        env[part.contract.demand], env["dt"] = float(drive.P_em[k, 0]), float(drive.dt[k])
        env.update(zip(outs["pre"], call("pre", env), strict=True))
        chosen = sim.traces[name1][k, 0], sim.traces[name2][k, 0]
        mine = float(rate_where_admissible(np.array(chosen[0]), np.array(chosen[1])))
        assert np.isfinite(mine), k  # the kernel's choice is admissible
        lo1, hi1 = sim.traces[name1 + "_min"][k, 0], sim.traces[name1 + "_max"][k, 0]
        u1 = np.concatenate([np.linspace(lo1, hi1, 121), [0.0]])[:, None]
        u2 = np.concatenate([np.linspace(-inner_span, inner_span, 481), [0.0]])[None, :]
        grid = rate_where_admissible(u1, u2)
        i, j = np.unravel_index(np.argmin(grid), grid.shape)
        # a finer grid around the coarse optimum
        h1, h2 = (hi1 - lo1) / 120, inner_span / 240
        f1 = np.clip(u1[i, 0] + np.linspace(-h1, h1, 81), lo1, hi1)[:, None]
        f2 = (u2[0, j] + np.linspace(-h2, h2, 81))[None, :]
        best = min(np.min(grid), np.min(rate_where_admissible(f1, f2)))
        worse += mine > best + 1e-6 * (1 + abs(best))
        moved += abs(chosen[1]) > 1.0
        env[outer], env[inner] = chosen
        env.update(zip(outs["forward"], call("forward", env), strict=True))
        for s, d in part.split["derivatives"].items():
            env[s] = env[s] + env["dt"] * env[d]
    return worse, moved, part, sim
