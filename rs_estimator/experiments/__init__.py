"""``rs-experiment``: the paper's examples, reproduced over many seeds.

Each sub-command is a module of this package exposing ``add_arguments(parser)`` and
``run(args) -> int``; the dispatcher only wires them to argparse.
"""

from __future__ import annotations

import argparse
import importlib
from typing import Optional, Sequence

COMMANDS = {
    'example1': 'Example 1: KF vs RS filter under model error (Tables 1 and 2)',
    'example2': 'Example 2: multi-pass and online estimation of A, KF- vs RS-driven',
    'damage': 'A plant whose A changes mid-run, tracked by the adaptive estimator',
    'convergence': 'Does the RS-driven estimator converge faster from a poor guess? Sign test',
    'joint': 'Joint A and C estimation, fed back, under plugin / covariance / exact statistics',
}


def main(argv: Optional[Sequence[str]] = None) -> int:
    parser = argparse.ArgumentParser(prog='rs-experiment', description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest='command', required=True, metavar='COMMAND')
    modules = {}
    for name, help_text in COMMANDS.items():
        module = importlib.import_module(f'rs_estimator.experiments.{name}')
        modules[name] = module
        module.add_arguments(sub.add_parser(name, help=help_text, description=help_text))
    args = parser.parse_args(argv)
    return int(modules[args.command].run(args) or 0)
