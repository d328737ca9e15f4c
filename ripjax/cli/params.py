"""``ripjax params [--preset NAME | --params FILE]``: a plant's parameters as JSON."""

from __future__ import annotations

import json

from ._common import add_plant_args, plant


def add_parser(subparsers):
    p = subparsers.add_parser("params", help="print a parameter preset as JSON")
    add_plant_args(p)
    p.set_defaults(func=run)
    return p


def run(args) -> int:
    from ..params import params_to_dict

    print(json.dumps(params_to_dict(plant(args)), indent=2))
    return 0
