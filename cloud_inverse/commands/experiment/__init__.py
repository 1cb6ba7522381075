"""``experiment NAME …``: the paper's experiments (§5.1) and the checks against
Cycles, on the project's own pipeline.

Each experiment is one module of this package, named as its sub-command, with
``add_arguments(parser)`` and ``run(args) -> int``; :data:`EXPERIMENTS` lists them
with their one-line help. A listed name whose module does not exist yet answers
"not built yet", as the top-level commands do (commands/__init__.py).
"""
from __future__ import annotations

from ...core.errors import CloudInverseError
from .. import add_subcommands, load

#: sub-command → one-line help; the module of the same name implements it
EXPERIMENTS = {
    "optimizers": "final O of each optimizer over N runs from random starts, equal evaluation budgets (paper §5.1)",
    "objectives": "the histogram objective against the pixel-wise squared difference (paper Fig. 7)",
    "cycles": "the model against converged Cycles renders of the same parameters after Apply",
    "masks": "the labelled photo benchmark: cloud masks and c_in against the truth",
    "photos": "render-back on Cycles-rendered photographs with hidden parameters",
}


def add_arguments(p) -> None:
    add_subcommands(p, EXPERIMENTS, __name__, dest="which", metavar="NAME")


def run(args) -> int:
    if not getattr(args, "which", None):
        raise CloudInverseError(f"name an experiment: {', '.join(EXPERIMENTS)}")
    mod = load(__name__, args.which)
    if mod is None:
        raise CloudInverseError(f"'experiment {args.which}' is not built yet")
    return mod.run(args)
