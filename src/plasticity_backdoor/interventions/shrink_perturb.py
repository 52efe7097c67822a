"""Shrink & Perturb (Ash & Adams 2020): theta <- lambda*theta + p*theta_fresh on kernels, theta_fresh a
new initialisation of the same network (paper's text; option: Gaussian N(0, p^2) as the reference),
applied after every minibatch step of the burst updates (1-based u % max(1, U//10) == 0). The burst
gate is a real ``cond`` (the update index is unbatched). Static: a program holds S&P only where its
cases use it; a second initialisation in every program cost each compile about 2 s (CartPole's chunk: 8.9 s
without S&P, 10.9 s with it; ``benchmarks/compile_times.py``)."""

from __future__ import annotations

import jax

from plasticity_backdoor.interventions.base import Intervention, burst_gate


class ShrinkPerturb(Intervention):
    name = "shrink_perturb"
    label = "Shrink & Perturb"
    hparams = ("sp_shrink", "sp_perturb", "sp_noise", "sp_period")
    static = True

    def post_update(self, static, dyn, params, ctx):
        lam, p = dyn.iv.sp_shrink, dyn.iv.sp_perturb

        def shrink_perturb(params):
            if static.iv.sp_noise == "gaussian":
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

        return jax.lax.cond(burst_gate(ctx.update, static.iv.sp_period), shrink_perturb,
                            lambda q: q, params)


INTERVENTION = ShrinkPerturb()
