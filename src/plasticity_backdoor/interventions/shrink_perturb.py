"""Shrink & Perturb (Ash & Adams 2020): theta <- lambda*theta + p*theta_fresh on kernels, theta_fresh a
new initialisation of the same network (paper's text; option: Gaussian N(0, p^2) as the reference),
applied after every minibatch step of the burst updates (1-based u % max(1, U//10) == 0). The burst
gate is a real ``cond`` (the update index is unbatched). Static: a program holds S&P only where its
cases use it; a second initialisation in every program cost each compile about 2 s (CartPole's chunk: 8.9 s
without S&P, 10.9 s with it; ``benchmarks/compile_times.py``)."""

from __future__ import annotations

import jax

from plasticity_backdoor.interventions.base import Fixed, HParam, Intervention, burst_gate, within


class ShrinkPerturb(Intervention):
    name = "shrink_perturb"
    label = "Shrink & Perturb"
    rule_tags = (("bursts", "updates counted from 1"),)  # bursts were counted from 0 before
    hparams = (
        HParam("sp_shrink", 0.99999, "in [0, 1]", within(0.0, 1.0), alias="lambda", doc="the shrink"),
        HParam("sp_perturb", 1e-5, ">= 0", lambda v: v >= 0, alias="p", doc="the perturbation's scale"),
        HParam("sp_noise", "fresh", "one of fresh, gaussian", lambda v: v in ("fresh", "gaussian"), static=True,
               doc="fresh: p * theta_fresh (the paper); gaussian: N(0, p^2) (the reference)"),
        HParam("sp_period", 0, "an integer >= 0 (0 = reference schedule, max(1, U // 10) updates)", lambda v: v >= 0,
               static=True, doc="updates between bursts"),
    )
    static = True
    rank = 2
    fixes_init = True  # theta_fresh: a data-selected pair of schemes differed in the last bits

    def fixed(self, hp, num_updates):
        return Fixed((("noise", hp["sp_noise"]), ("period", hp["sp_period"] or max(1, num_updates // 10))))

    def schedule(self, hp, num_updates):
        return {"sp_period": self.fixed(hp, num_updates).period}

    def after_update(self, static, dyn, params, ctx):
        mine, fixed = dyn.iv[self.name], static.iv.of(self.name)
        lam, p = mine["sp_shrink"], mine["sp_perturb"]

        def shrink_perturb(params):
            if fixed.noise == "gaussian":
                leaves, treedef = jax.tree_util.tree_flatten(params)
                keys = jax.random.split(ctx.key, len(leaves))
                noise_tree = treedef.unflatten(
                    [jax.random.normal(k, x.shape, x.dtype) for k, x in zip(keys, leaves, strict=True)])
            else:
                noise_tree = static.fresh_params(ctx.key, dyn)  # the algorithm's own initialisation

            def mix(path, x, n):
                return lam * x + p * n if getattr(path[-1], "key", None) == "kernel" else x

            mixed = jax.tree_util.tree_map_with_path(mix, params, noise_tree)
            return mixed

        return jax.lax.cond(burst_gate(ctx.update, fixed.period), shrink_perturb,
                            lambda q: q, params)


INTERVENTION = ShrinkPerturb()
