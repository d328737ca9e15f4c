"""``ripjax model [--preset NAME | --params FILE] [--json]``: the linear models (A, B, C, D,
eigenvalues, controllability and observability ranks) at the upright and down equilibria."""

from __future__ import annotations

import json

from ._common import add_plant_args, plant


def add_parser(subparsers):
    p = subparsers.add_parser("model", help="linear models at the upright and down equilibria")
    add_plant_args(p)
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=run)
    return p


def _model_dict(p) -> dict:
    from ..linear import ctrb_rank, linearize, obsv_rank

    out = {}
    for at in ("upright", "down"):
        m = linearize(p, at)
        eig = m.eigenvalues
        order = sorted(range(4), key=lambda i: (eig[i].real, eig[i].imag))
        eig = eig[order]
        out[at] = {
            "A": m.A.tolist(),
            "B": m.B.tolist(),
            "C": m.C.tolist(),
            "D": m.D.tolist(),
            "eig_real": [float(e.real) for e in eig],
            "eig_imag": [float(e.imag) for e in eig],
            "ctrb_rank": ctrb_rank(m),
            "obsv_rank": obsv_rank(m),
        }
    return out


def _fmt_matrix(name: str, rows) -> str:
    lines = [f"  {name} ="]
    for r in rows:
        lines.append("    [" + "  ".join(f"{v: .6g}".rjust(13) for v in r) + " ]")
    return "\n".join(lines)


def run(args) -> int:
    d = _model_dict(plant(args))
    if args.json:
        print(json.dumps(d))
        return 0
    print("state x = (theta, theta_dot, alpha, alpha_dot); alpha = 0 down, pi upright; u = V [volt]")
    for at, m in d.items():
        print(f"\n{at} equilibrium:")
        for k in ("A", "B", "C", "D"):
            print(_fmt_matrix(k, m[k]))
        eig = ", ".join(
            f"{re:.6g}" + (f"{im:+.6g}j" if im else "") for re, im in zip(m["eig_real"], m["eig_imag"])
        )
        print(f"  eigenvalues: {eig}")
        print(f"  controllability rank: {m['ctrb_rank']}, observability rank (theta, alpha): {m['obsv_rank']}")
    return 0
