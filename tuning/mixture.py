"""Tuning over a mixture of flight families: several scenario batches (Case 2, the circle, the
slalom, a user's waypoint file, ...), each with a weight, trained and validated together.

The families cannot share one batch: each has its own reference (its own traced program), and
their sizes may differ. A ``Mixture`` holds one Scenario batch per family. Its per-sample costs
are each family's, concatenated, every cost (and its gradient) multiplied by w_f B / B_f (w_f the
family's normalised weight, B_f its size, B the total), so that the mean the objective takes over
the concatenation is the weighted mixture of the families' means:

    (1/B) sum_f sum_{i in f} (w_f B / B_f) J_i  =  sum_f w_f mean_{i in f} J_i.

Crashes keep their meaning (a crashed flight of family f costs w_f B / B_f x its crash cost, more
than any flight of f that did not crash), the robust per-sample clip and the CVaR objective act
on the weighted costs, and nothing else in the step changes: a mixture goes wherever a batch goes
(``tuning.init``, ``tuning.step``, ``tuning.loss_fn``).
"""

from __future__ import annotations

import math

import jax

import ftcjax

__all__ = ["Mixture"]


@jax.tree_util.register_pytree_node_class
class Mixture:
    """Flight families trained together: ``batches`` (one ``ftcjax.Scenario`` batch per family),
    ``weights`` (one positive number each, normalised to sum 1; default equal), ``names`` (one
    label each; default family0, family1, ...). Weights and names are static."""

    def __init__(self, batches, weights=None, names=None):
        batches = tuple(batches)
        if not batches:
            raise ValueError("Mixture needs at least one batch")
        weights = (1.0,) * len(batches) if weights is None else tuple(weights)
        names = tuple(f"family{i}" for i in range(len(batches))) if names is None else tuple(names)
        if len(weights) != len(batches) or len(names) != len(batches):
            raise ValueError(f"Mixture: {len(batches)} batches, {len(weights)} weights and {len(names)} names; "
                             "give one weight and one name per batch")
        if not all(isinstance(w, (int, float)) and math.isfinite(w) and w > 0 for w in weights):
            raise ValueError(f"Mixture weights must be finite numbers > 0, got {weights}")
        if len(set(names)) != len(names):
            raise ValueError(f"Mixture names must be distinct, got {names}")
        total = float(sum(weights))
        self.batches, self.weights, self.names = batches, tuple(float(w) / total for w in weights), names

    def tree_flatten(self):
        return (self.batches,), (self.weights, self.names)

    @classmethod
    def tree_unflatten(cls, aux, children):
        out = cls.__new__(cls)
        out.batches, (out.weights, out.names) = tuple(children[0]), aux
        return out

    def sizes(self):
        return tuple(ftcjax.batch_size(b) for b in self.batches)

    def scales(self):
        """w_f B / B_f per family: the multiplier of its per-sample costs (module docstring)."""
        sizes = self.sizes()
        total = sum(sizes)
        return tuple(w * total / n for w, n in zip(self.weights, sizes, strict=True))

    def validate(self, nb: int = 1):
        """Each family's checks (``Scenario.validate``), named by family."""
        for name, b in zip(self.names, self.batches, strict=True):
            if not isinstance(b, ftcjax.Scenario):
                raise TypeError(f"Mixture family {name}: a Scenario batch is needed, got {type(b).__name__}")
            try:
                b.validate(nb)
            except ValueError as e:
                raise ValueError(f"Mixture family {name}: {e}") from None
        return self

    def __repr__(self):
        fams = zip(self.names, self.sizes(), self.weights, strict=True)
        return f"Mixture({', '.join(f'{n}: {s} flights x {w:.3g}' for n, s, w in fams)})"
