"""The stacked update of K runs: IQL / BC (:class:`StackedIQL`), FISOR-style (:class:`StackedFISOR`) and
DWBC (:class:`StackedDWBC`); hand-written loss phases on the stacked MLPs of :mod:`.mlp`, one fused
Adam per network, device-side non-finite tracking."""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence

import torch
from torch import Tensor

from fanav_trl.learn.dwbc import D_CLIP, dwbc_weights, scaled_log_pi
from fanav_trl.learn.feasibility import feasibility_weights
from fanav_trl.learn.fused.mlp import (
    flat_params,
    layer_dtypes,
    mlp_backward,
    mlp_flops,
    mlp_forward,
    stack_linear,
    unstack_linear,
)
from fanav_trl.learn.fused.platform import DENORMAL_FLUSH_EVERY, check_precision, flush_denormals
from fanav_trl.learn.fused.sampler import Batch
from fanav_trl.learn.methods import METHODS

__all__ = ["MAX_WEIGHT", "StackedIQL", "StackedFISOR", "StackedDWBC"]

MAX_WEIGHT = 100.0  # advantage-weight clamp of IQLLoss


def _adam(params: list[Tensor], lr: float) -> torch.optim.Optimizer:
    """Fused Adam on a CPU or a GPU (its kernel exists there), foreach Adam elsewhere."""
    if params[0].device.type in ("cpu", "cuda"):
        try:
            return torch.optim.Adam(params, lr=lr, fused=True)
        except (RuntimeError, TypeError, ValueError):
            pass
    return torch.optim.Adam(params, lr=lr, foreach=True)


class StackedIQL:
    """K IQL runs (any of iql_ca / iql_so / iql_dm, same shapes) or K BC runs, updated together.

    Holds, per network, stacked float32 master parameters, the twin-Q targets and one fused Adam per
    network (the V, Q and actor optimizers of every run at once). :meth:`step` is Algorithm 1 for all
    runs on given batches (see the module doc); :meth:`write_back` copies run ``k`` into its TorchRL
    loss module, :meth:`state_dict`/:meth:`load_run_state` carry run ``k``'s optimizer state.

    Args:
        actor_params / value_params / q_params / target_q_params: per run, the flat lists of the
            TorchRL modules' nn.Linear tensors (``loss.actor_network_params`` etc., Q stacked ``[n_q, ...]``);
            ``value_params`` etc. are None for BC.
        mask_by_exp: per run, whether the actor imitates only ``is_exp`` rows (IQL-CA) or every row.
        scale_bias, scale_min, scale_lb: the actor's ``scale = max(softplus(x + bias) + min, lb)``.
    """

    def __init__(
        self,
        actor_params,
        value_params=None,
        q_params=None,
        target_q_params=None,
        *,
        mask_by_exp: Sequence[bool],
        scale_bias: float,
        scale_min: float,
        scale_lb: float,
        gamma: float = 0.99,
        expectile: float = 0.7,
        temperature: float = 1.0,
        tau: float = 0.005,
        lr: float = 3e-4,
        loss_function: str = "l2",
        precision: str = "fp32",
        compile: bool = False,
        device: str | torch.device = "cpu",
    ):
        self.device = torch.device(device)
        self.K = len(actor_params)
        self.critic = value_params is not None
        if loss_function != "l2":
            raise ValueError(
                f"the fused update implements loss_function='l2' only (got {loss_function!r}); "
                "use fused=False for other TD losses"
            )
        self.lowp_dtype = check_precision(precision, self.device)
        self.precision = precision
        self.gamma, self.expectile, self.beta = float(gamma), float(expectile), float(temperature)
        self.tau = 1.0 - (1.0 - float(tau))  # the weight SoftUpdate's lerp uses
        self.scale_bias, self.scale_min, self.scale_lb = float(scale_bias), float(scale_min), float(scale_lb)
        self.mask_by_exp = torch.tensor(list(mask_by_exp), dtype=torch.bool, device=self.device).unsqueeze(1)
        self.half_log_2pi = math.log(math.sqrt(2 * math.pi))

        def on_device(ts):  # plain tensors: the gradients are computed by hand (mlp_backward)
            return _on(ts, self.device)

        lowp = self.lowp_dtype
        self.actor = on_device(stack_linear(actor_params, None))
        self.opt = {"actor": _adam(self.actor, lr)}
        self.dtypes = {"actor": layer_dtypes(self.actor, lowp, self.device)}
        if self.critic:
            self.n_q = q_params[0][0].shape[0]
            self.value = on_device(stack_linear(value_params, None))
            self.q = on_device(stack_linear(q_params, self.n_q))
            self.q_target = on_device(stack_linear(target_q_params, self.n_q))
            self.opt["value"] = _adam(self.value, lr)
            self.opt["qvalue"] = _adam(self.q, lr)
            self.dtypes["value"] = layer_dtypes(self.value, lowp, self.device)
            self.dtypes["q"] = layer_dtypes(self.q, lowp, self.device)
        self._fast_adam: dict[str, tuple] = {}
        self.first_bad = {
            n: torch.zeros(self.K, dtype=torch.int64, device=self.device)
            for n in (("loss_value", "loss_qvalue", "loss_actor") if self.critic else ("loss_actor",))
        }
        self.step_count = torch.zeros((), dtype=torch.int64, device=self.device)
        self._phases = self._eager_phases()
        self.compiled = False
        if compile:
            self._compile()

    # ---------------------------------------------------------------- construction from Run objects
    @classmethod
    def from_runs(
        cls,
        runs,
        *,
        precision: str | None = None,
        compile: bool | None = None,
        device: str | torch.device | None = None,
    ) -> StackedIQL:
        """An engine over the networks of training ``Run`` objects (same sizes and hyperparameters), on
        ``device`` (default: the runs' device; the stacked copies of their parameters are made there)."""
        cfg = runs[0].cfg
        specs = [METHODS[r.cfg.method] for r in runs]
        unfused = sorted({sp.name for sp in specs if sp.fused is None})
        if unfused:
            raise ValueError(
                f"method(s) {unfused} have no fused phase; train them with train_stack (the generic "
                "stacked path, ReferenceEngine) or fused=False"
            )
        kinds = sorted({sp.fused for sp in specs})
        if len(kinds) > 1:
            raise ValueError(
                f"runs of phase sets {kinds} cannot share a stack (BC has no critics; fisor and dwbc have "
                "their own networks); stack them separately"
            )
        kind = kinds[0]
        if kind in ("iql", "fisor") and cfg.num_qvalue_nets < 2:
            raise ValueError(
                f"the fused update stacks twin critics (num_qvalue_nets >= 2, got {cfg.num_qvalue_nets}); "
                "use fused=False for a single Q net"
            )
        engine_cls = {"iql": StackedIQL, "bc": StackedIQL, "fisor": StackedFISOR, "dwbc": StackedDWBC}[kind]
        if not issubclass(engine_cls, cls):
            raise ValueError(f"{cls.__name__}.from_runs cannot build the {kind!r} phase set; use StackedIQL.from_runs")
        ext = _scale_mapping(runs[0].actor)
        kw = {}
        if kind in ("iql", "fisor"):
            kw = dict(
                value_params=[flat_params(r.loss.value_network_params) for r in runs],
                q_params=[flat_params(r.loss.qvalue_network_params) for r in runs],
                target_q_params=[flat_params(r.loss.target_qvalue_network_params) for r in runs],
            )
        kw.update(engine_cls._extra_from_runs(runs))
        return engine_cls(
            [flat_params(r.loss.actor_network_params) for r in runs],
            **kw,
            mask_by_exp=[sp.actor_mask == "exp" for sp in specs],
            **ext,
            gamma=cfg.gamma,
            expectile=cfg.expectile,
            temperature=cfg.temperature,
            tau=cfg.tau,
            lr=cfg.lr,
            loss_function=cfg.loss_function,
            precision=getattr(cfg, "precision", "fp32") if precision is None else precision,
            compile=getattr(cfg, "compile", False) if compile is None else compile,
            device=runs[0].device if device is None else device,
        )

    @classmethod
    def _extra_from_runs(cls, runs) -> dict:
        """The constructor arguments a subclass adds (its own networks and settings, read from the losses)."""
        return {}

    def _pairs(self, loss) -> list:
        """(stacked network, the loss module's matching params, twin count) for every network."""
        pairs = [(self.actor, loss.actor_network_params, None)]
        if self.critic:
            pairs += [
                (self.value, loss.value_network_params, None),
                (self.q, loss.qvalue_network_params, self.n_q),
                (self.q_target, loss.target_qvalue_network_params, self.n_q),
            ]
        return pairs

    def write_back(self, k: int, loss) -> None:
        """Copy run ``k``'s parameters (and target Q) into its TorchRL loss module, in place."""
        with torch.no_grad():
            for stacked, tdp, n in self._pairs(loss):
                for dst, src in zip(flat_params(tdp), unstack_linear(stacked, k, n)):
                    dst.data.copy_(src)

    def state_dict(self, k: int) -> dict:
        """Run ``k``'s optimizer state in the fused layout (plain tensors)."""
        out = {}
        for name, opt in self.opt.items():
            params = opt.param_groups[0]["params"]
            st = [opt.state.get(p, {}) for p in params]
            if not st[0]:
                out[name] = None
                continue
            G = params[0].shape[0]
            per = G // self.K
            out[name] = {
                "step": st[0]["step"].detach().cpu().clone(),
                "exp_avg": [s["exp_avg"][k * per : (k + 1) * per].detach().cpu().clone() for s in st],
                "exp_avg_sq": [s["exp_avg_sq"][k * per : (k + 1) * per].detach().cpu().clone() for s in st],
            }
        return out

    def load_run_state(self, k: int, sd: dict) -> None:
        """Restore run ``k``'s optimizer state from :meth:`state_dict` (parameters come via the loss)."""
        for name, opt in self.opt.items():
            src = sd.get(name)
            if src is None:
                continue
            self._fast_adam.pop(name, None)  # rebuilt from the optimizer state at the next step
            params = opt.param_groups[0]["params"]
            per = params[0].shape[0] // self.K
            for p, m, v in zip(params, src["exp_avg"], src["exp_avg_sq"]):
                st = opt.state[p]
                if not st:
                    st["step"] = src["step"].clone().to(device=p.device, dtype=torch.float32)
                    st["exp_avg"] = torch.zeros_like(p, memory_format=torch.preserve_format)
                    st["exp_avg_sq"] = torch.zeros_like(p, memory_format=torch.preserve_format)
                elif not torch.equal(st["step"], src["step"].to(device=st["step"].device, dtype=st["step"].dtype)):
                    raise ValueError("runs of one stack must resume from the same step")
                st["exp_avg"][k * per : (k + 1) * per].copy_(m)
                st["exp_avg_sq"][k * per : (k + 1) * per].copy_(v)

    def load_params(self, k: int, loss) -> None:
        """Copy run ``k``'s parameters from its TorchRL loss module into the stack (inverse of write_back)."""
        with torch.no_grad():
            for stacked, tdp, n in self._pairs(loss):
                for dst, src in zip(unstack_linear(stacked, k, n), flat_params(tdp)):
                    dst.copy_(src)

    # ---------------------------------------------------------------- the loss phases (pure functions)
    def _q_in(self, sa: Tensor) -> Tensor:
        K, B, F = sa.shape
        return sa.unsqueeze(1).expand(K, self.n_q, B, F).reshape(K * self.n_q, B, F)

    def _min_q(self, q_params, sa: Tensor) -> Tensor:
        K, B = sa.shape[:2]
        out, _ = mlp_forward(q_params, self.dtypes["q"], self._q_in(sa))
        return out.view(K, self.n_q, B).amin(1)

    def _value_phase(self, value, q_target, sa, obs):
        """Expectile regression of V(s) toward min_j Q_target_j(s, a): (loss [K], V gradients)."""
        K, B = obs.shape[:2]
        tq = self._min_q(q_target, sa)
        v, saved = mlp_forward(value, self.dtypes["value"], obs, keep=True)
        diff = tq - v.view(K, B)
        w = torch.where(diff > 0, self.expectile, 1.0 - self.expectile)
        loss = (w * diff.square()).mean(-1)
        g = (-2.0 / B) * w * diff  # d loss / d v
        return loss, mlp_backward(saved, g.unsqueeze(-1))

    def _qvalue_phase(self, value, q, sa, obs_after_v, reward, not_term):
        """TD(0) to r + gamma (1 - term) V(s') for each Q net, summed over nets: (loss [K], V on the
        actor rows [K, B_actor], Q gradients). ``obs_after_v = cat(s', s_actor)`` goes through V once."""
        K, B = sa.shape[:2]
        v_all, _ = mlp_forward(value, self.dtypes["value"], obs_after_v)
        v_all = v_all.view(K, -1)  # V(s') then V(s_actor)
        qv, saved = mlp_forward(q, self.dtypes["q"], self._q_in(sa), keep=True)
        target = reward + self.gamma * not_term * v_all[:, :B]
        err = qv.view(K, self.n_q, B) - target.unsqueeze(1)
        loss = err.square().mean(-1).sum(1)
        g = (2.0 / B) * err  # d loss / d q_j
        return loss, v_all[:, B:], mlp_backward(saved, g.reshape(K * self.n_q, B, 1))

    def _log_prob(self, actor, obs, u, logdet, keep: bool = True):
        """The TanhNormal log-likelihood ``[K, B]`` of the dataset actions (a Normal log-density of
        their pre-image ``u`` minus the log-det) and what :meth:`_log_prob_backward` needs."""
        out, saved = mlp_forward(actor, self.dtypes["actor"], obs, keep=keep)
        A = u.shape[-1]
        loc, raw = out[..., :A], out[..., A:]
        pre = raw + self.scale_bias
        s0 = torch.nn.functional.softplus(pre) + self.scale_min
        scale = s0.clamp_min(self.scale_lb)
        z = (u - loc) / scale
        log_prob = (-0.5 * z.square() - scale.log() - self.half_log_2pi).sum(-1) - logdet
        return log_prob, (saved, z, scale, s0, pre)

    def _log_prob_backward(self, ctx, c: Tensor) -> list[Tensor]:
        """Actor gradients of ``-sum(c * log_prob)`` (``c [K, B, 1]``), through ``z = (u - loc) / scale``
        and the scale mapping."""
        saved, z, scale, s0, pre = ctx
        d_loc = -c * z / scale
        d_scale = -c * (z.square() - 1.0) / scale
        d_raw = torch.where(s0 >= self.scale_lb, d_scale * torch.sigmoid(pre), 0.0)
        return mlp_backward(saved, torch.cat([d_loc, d_raw], -1))

    def _actor_phase(self, actor, q_target, sa, obs, u, logdet, mask, v_actor):
        """Advantage-weighted (IQL) or plain (BC) negative log-likelihood, masked mean per run:
        (loss [K], mean -log pi over all rows [K], actor gradients)."""
        log_prob, ctx = self._log_prob(actor, obs, u, logdet)
        m = mask.to(log_prob.dtype)
        denom = m.sum(-1, keepdim=True).clamp_min(torch.finfo(log_prob.dtype).tiny)
        if v_actor is None:
            wm = m
        else:
            tq = self._min_q(q_target, sa)
            wm = torch.exp((tq - v_actor) * self.beta).clamp_max(MAX_WEIGHT) * m
        loss = -(wm * log_prob).sum(-1) / denom.squeeze(-1)
        # d loss / d log_prob = -wm / denom; then through z = (u - loc) / scale and the scale mapping
        grads = self._log_prob_backward(ctx, (wm / denom).unsqueeze(-1))
        return loss, -log_prob.mean(-1), grads

    def _eager_phases(self) -> dict:
        return {"value": self._value_phase, "qvalue": self._qvalue_phase, "actor": self._actor_phase}

    def _compile(self) -> None:
        try:
            self._phases = {k: torch.compile(f, dynamic=False) for k, f in self._phases.items()}
            self.compiled = True
        except Exception as err:  # noqa: BLE001 -- any backend failure falls back to eager
            warnings.warn(f"torch.compile unavailable ({err}); the fused update runs eagerly", stacklevel=2)

    def _run_phase(self, name, *args):
        try:
            return self._phases[name](*args)
        except Exception as err:  # noqa: BLE001
            if not self.compiled:
                raise
            warnings.warn(f"torch.compile failed ({type(err).__name__}: {err}); falling back to eager", stacklevel=2)
            self._phases = self._eager_phases()
            self.compiled = False
            return self._phases[name](*args)

    def _track(self, name: str, loss: Tensor) -> None:
        fb = self.first_bad[name]
        fb.copy_(torch.where((fb == 0) & ~torch.isfinite(loss), self.step_count, fb))

    def _adam_step(self, name: str, grads: list[Tensor]) -> None:
        """One Adam step of network ``name`` with the given gradients (summed over runs: block-diagonal).

        The first step goes through ``torch.optim.Adam.step`` (it creates the state); later ones call
        the same fused kernel directly on that state, skipping the optimizer's per-call Python work.
        """
        opt = self.opt[name]
        fast = self._fast_adam.get(name)
        if fast is not None:
            params, exp_avg, exp_avg_sq, steps, hp = fast
            torch._foreach_add_(steps, 1)
            torch._fused_adam_(params, grads, exp_avg, exp_avg_sq, [], steps, **hp)
            return
        params = opt.param_groups[0]["params"]
        for p, g in zip(params, grads):
            p.grad = g
        opt.step()
        for p in params:
            p.grad = None
        group = opt.param_groups[0]
        if group.get("fused") and not group["amsgrad"] and not group["weight_decay"] and not group["maximize"]:
            st = [opt.state[p] for p in params]
            hp = dict(
                amsgrad=False,
                lr=group["lr"],
                beta1=group["betas"][0],
                beta2=group["betas"][1],
                weight_decay=0.0,
                eps=group["eps"],
                maximize=False,
                grad_scale=None,
                found_inf=None,
            )
            self._fast_adam[name] = (
                params,
                [s["exp_avg"] for s in st],
                [s["exp_avg_sq"] for s in st],
                [s["step"] for s in st],
                hp,
            )

    # ---------------------------------------------------------------- one Algorithm-1 step
    def step(self, mix: Batch | None, act: Batch | None) -> dict[str, Tensor]:
        """V step, Q step, soft target update, actor step (``act=None``: the actor uses ``mix``).

        Returns per-run losses ``[K]`` (device tensors; nothing is synchronised)."""
        self.step_count += 1
        out: dict[str, Tensor] = {}
        if act is None:
            act = mix
        v_actor = None
        if self.critic:
            lv, gv = self._run_phase("value", self.value, self.q_target, mix.sa, mix.obs)
            self._adam_step("value", gv)
            both = torch.cat([mix.next_obs, act.obs], 1)
            lq, v_actor, gq = self._run_phase("qvalue", self.value, self.q, mix.sa, both, mix.reward, mix.not_term)
            self._adam_step("qvalue", gq)
            torch._foreach_lerp_(self.q_target, self.q, self.tau)
            out["loss_value"], out["loss_qvalue"] = lv, lq
            self._track("loss_value", lv)
            self._track("loss_qvalue", lq)
        mask = act.is_exp | ~self.mask_by_exp
        la, ent, ga = self._run_phase(
            "actor",
            self.actor,
            self.q_target if self.critic else None,
            act.sa,
            act.obs,
            act.u,
            act.logdet,
            mask,
            v_actor,
        )
        self._adam_step("actor", ga)
        if self.device.type == "cpu" and int(self.step_count) % DENORMAL_FLUSH_EVERY == 0:
            self.flush_denormal_moments()
        self._track("loss_actor", la)
        out["loss_actor"] = la
        out["entropy"] = ent
        return out

    def flush_denormal_moments(self) -> None:
        """Set Adam moments below float32's smallest normal number to zero (every
        ``DENORMAL_FLUSH_EVERY`` steps on a CPU).

        Parameters whose gradient stays zero (weights behind dead ReLU units) have moments that decay
        by beta1 / beta2 per step into the denormal range, where x86 CPUs compute far slower, and a
        long run's stack holds enough of them to slow every fused Adam step several-fold
        (``bench/denormal_adam.py``, docs/performance.md). A moment that small moves its
        parameter by < 1e-30 lr, so zeroing it (what the CPU's flush-to-zero mode does) changes
        nothing else; ``torch.set_flush_denormal(True)`` reaches only threads started after it, which
        is why the recipes call it first thing and this runs as well.
        """
        flush_denormals(
            st[key] for opt in self.opt.values() for st in opt.state.values() for key in ("exp_avg", "exp_avg_sq")
        )

    def check_finite(self) -> tuple[str, int, int] | None:
        """(loss name, run index, step) of the earliest non-finite loss so far, or None (one host sync)."""
        found = None
        for name, fb in self.first_bad.items():
            fb = fb.cpu()
            for k in range(self.K):
                s = int(fb[k])
                if s and (found is None or s < found[2]):
                    found = (name, k, s)
        return found

    # ---------------------------------------------------------------- work per step, for benchmarks
    def flops_per_step(self, batch_size: int) -> int:
        """Matmul FLOPs of one :meth:`step` for all K runs (forward, backward weight and input grads)."""
        aw = [self.actor[0].shape[1]] + [w.shape[2] for w in self.actor[::2]]
        f = self.K * mlp_flops(aw, batch_size, backward=True)
        if self.critic:
            vw = [self.value[0].shape[1]] + [w.shape[2] for w in self.value[::2]]
            qw = [self.q[0].shape[1]] + [w.shape[2] for w in self.q[::2]]
            nq = self.K * self.n_q
            f += nq * mlp_flops(qw, batch_size)  # target twin Q on the critic batch
            f += self.K * mlp_flops(vw, batch_size, backward=True)  # V step
            f += self.K * mlp_flops(vw, 2 * batch_size)  # V(s') and V(s_actor)
            f += nq * mlp_flops(qw, batch_size, backward=True)  # Q step
            f += nq * mlp_flops(qw, batch_size)  # target twin Q on the actor batch
        return f


def _on(ts, device) -> list[Tensor]:
    return [t.to(device) for t in ts]


class StackedFISOR(StackedIQL):
    """K FISOR-style runs (:class:`~fanav_trl.learn.feasibility.FeasibilityIQLLoss`) updated together.

    IQL's V and twin Q phases, then the feasibility critics on the same critic batch -- ``V_h`` by the
    reversed expectile toward ``max_j Q_h_target_j(s, a)``, the twin ``Q_h`` toward the HJ target
    ``h`` (terminated) or ``(1 - gamma) h + gamma max(h, V_h(s'))`` with ``V_h`` after its step --
    the soft update of both target twins, and the actor on its batch with FISOR's piecewise weights
    (:func:`~fanav_trl.learn.feasibility.feasibility_weights` of ``V_h``, ``max_j Q_h_target_j`` and
    ``min_j Q_target_j - V``). ``V_h`` runs once after its step on ``cat(s', s_actor)`` (the HJ target
    and the actor's branch), as V does for the TD target and the baseline. The batches need the cost
    column (:class:`~fanav_trl.learn.fused.FusedData` of rows with ``("next", "collision")``).
    """

    def __init__(self, actor_params, value_params, q_params, target_q_params, *, fvalue_params, fq_params,
                 target_fq_params, feasibility_expectile: float, feasibility_temperature: float,
                 feasibility_max_weight: float, cost_scale: float, **kw):  # fmt: skip
        self.tau_h, self.beta_h = float(feasibility_expectile), float(feasibility_temperature)
        self.max_w_h, self.cost_scale = float(feasibility_max_weight), float(cost_scale)
        super().__init__(actor_params, value_params, q_params, target_q_params, **kw)
        self.value_h = _on(stack_linear(fvalue_params, None), self.device)
        self.q_h = _on(stack_linear(fq_params, self.n_q), self.device)
        self.q_h_target = _on(stack_linear(target_fq_params, self.n_q), self.device)
        lr = self.opt["value"].param_groups[0]["lr"]
        self.opt["feasibility_value"] = _adam(self.value_h, lr)
        self.opt["feasibility_qvalue"] = _adam(self.q_h, lr)
        self.dtypes["value_h"] = layer_dtypes(self.value_h, self.lowp_dtype, self.device)
        self.dtypes["q_h"] = layer_dtypes(self.q_h, self.lowp_dtype, self.device)
        for name in ("loss_feasibility_value", "loss_feasibility_qvalue"):
            self.first_bad[name] = torch.zeros(self.K, dtype=torch.int64, device=self.device)

    @classmethod
    def _extra_from_runs(cls, runs) -> dict:
        loss = runs[0].loss
        return dict(
            fvalue_params=[flat_params(r.loss.feasibility_value_network_params) for r in runs],
            fq_params=[flat_params(r.loss.feasibility_qvalue_network_params) for r in runs],
            target_fq_params=[flat_params(r.loss.target_feasibility_qvalue_network_params) for r in runs],
            feasibility_expectile=loss.feasibility_expectile,
            feasibility_temperature=loss.feasibility_temperature,
            feasibility_max_weight=loss.feasibility_max_weight,
            cost_scale=loss.cost_scale,
        )

    def _pairs(self, loss) -> list:
        return super()._pairs(loss) + [
            (self.value_h, loss.feasibility_value_network_params, None),
            (self.q_h, loss.feasibility_qvalue_network_params, self.n_q),
            (self.q_h_target, loss.target_feasibility_qvalue_network_params, self.n_q),
        ]

    def _max_q(self, q_params, sa: Tensor) -> Tensor:
        K, B = sa.shape[:2]
        out, _ = mlp_forward(q_params, self.dtypes["q_h"], self._q_in(sa))
        return out.view(K, self.n_q, B).amax(1)

    def _feasibility_value_phase(self, value_h, q_h_target, sa, obs):
        """Reversed expectile of ``V_h(s)`` toward ``max_j Q_h_target_j(s, a)``: (loss [K], V_h gradients)."""
        K, B = obs.shape[:2]
        tq = self._max_q(q_h_target, sa)
        v, saved = mlp_forward(value_h, self.dtypes["value_h"], obs, keep=True)
        diff = tq - v.view(K, B)
        w = torch.where(diff < 0, self.tau_h, 1.0 - self.tau_h)
        loss = (w * diff.square()).mean(-1)
        return loss, mlp_backward(saved, ((-2.0 / B) * w * diff).unsqueeze(-1))

    def _feasibility_qvalue_phase(self, value_h, q_h, sa, obs_after_v, cost, not_term):
        """Each twin ``Q_h`` toward the HJ target, summed over twins: (loss [K], V_h on the actor rows, Q_h
        gradients). ``obs_after_v = cat(s', s_actor)`` goes through ``V_h`` once."""
        K, B = sa.shape[:2]
        v_all, _ = mlp_forward(value_h, self.dtypes["value_h"], obs_after_v)
        v_all = v_all.view(K, -1)
        h = torch.where(cost > 0, self.cost_scale, -1.0)
        target = torch.where(not_term > 0, (1.0 - self.gamma) * h + self.gamma * torch.maximum(h, v_all[:, :B]), h)
        qv, saved = mlp_forward(q_h, self.dtypes["q_h"], self._q_in(sa), keep=True)
        err = qv.view(K, self.n_q, B) - target.unsqueeze(1)
        loss = err.square().mean(-1).sum(1)
        return loss, v_all[:, B:], mlp_backward(saved, ((2.0 / B) * err).reshape(K * self.n_q, B, 1))

    def _fisor_actor_phase(self, actor, q_target, q_h_target, sa, obs, u, logdet, v_actor, vh_actor):
        """FISOR's weighted negative log-likelihood, mean over the rows: (loss [K], mean -log pi [K],
        infeasible share [K], actor gradients)."""
        B = obs.shape[1]
        w, infeasible = feasibility_weights(
            vh_actor, self._max_q(q_h_target, sa), self._min_q(q_target, sa) - v_actor, temperature=self.beta,
            feasibility_temperature=self.beta_h, feasibility_max_weight=self.max_w_h,
        )  # fmt: skip
        log_prob, ctx = self._log_prob(actor, obs, u, logdet)
        loss = -(w * log_prob).mean(-1)
        grads = self._log_prob_backward(ctx, (w / B).unsqueeze(-1))
        return loss, -log_prob.mean(-1), infeasible.float().mean(-1), grads

    def _eager_phases(self) -> dict:
        return {
            **super()._eager_phases(),
            "feasibility_value": self._feasibility_value_phase,
            "feasibility_qvalue": self._feasibility_qvalue_phase,
            "fisor_actor": self._fisor_actor_phase,
        }

    def step(self, mix: Batch | None, act: Batch | None) -> dict[str, Tensor]:
        """V, Q, V_h, Q_h steps on ``mix``, the soft update of both target twins, the actor on ``act``."""
        if mix is None or mix.cost is None:
            raise ValueError("the FISOR-style update needs a critic batch with the cost column (rows with "
                             "('next', 'collision'); see FusedData)")  # fmt: skip
        self.step_count += 1
        act = mix if act is None else act
        lv, gv = self._run_phase("value", self.value, self.q_target, mix.sa, mix.obs)
        self._adam_step("value", gv)
        both = torch.cat([mix.next_obs, act.obs], 1)
        lq, v_actor, gq = self._run_phase("qvalue", self.value, self.q, mix.sa, both, mix.reward, mix.not_term)
        self._adam_step("qvalue", gq)
        lvh, gvh = self._run_phase("feasibility_value", self.value_h, self.q_h_target, mix.sa, mix.obs)
        self._adam_step("feasibility_value", gvh)
        lqh, vh_actor, gqh = self._run_phase(
            "feasibility_qvalue", self.value_h, self.q_h, mix.sa, both, mix.cost, mix.not_term
        )
        self._adam_step("feasibility_qvalue", gqh)
        torch._foreach_lerp_(self.q_target + self.q_h_target, self.q + self.q_h, self.tau)
        la, ent, infeasible, ga = self._run_phase(
            "fisor_actor", self.actor, self.q_target, self.q_h_target, act.sa, act.obs, act.u, act.logdet,
            v_actor, vh_actor,
        )  # fmt: skip
        self._adam_step("actor", ga)
        if self.device.type == "cpu" and int(self.step_count) % DENORMAL_FLUSH_EVERY == 0:
            self.flush_denormal_moments()
        out = {"loss_value": lv, "loss_qvalue": lq, "loss_feasibility_value": lvh, "loss_feasibility_qvalue": lqh,
               "loss_actor": la}  # fmt: skip
        for name, value in out.items():
            self._track(name, value)
        out["entropy"], out["infeasible_share"] = ent, infeasible
        return out

    def flops_per_step(self, batch_size: int) -> int:
        return 2 * super().flops_per_step(batch_size) - self._actor_flops(batch_size)

    def _actor_flops(self, batch_size: int) -> int:
        aw = [self.actor[0].shape[1]] + [w.shape[2] for w in self.actor[::2]]
        return self.K * mlp_flops(aw, batch_size, backward=True)


class StackedDWBC(StackedIQL):
    """K DWBC runs (:class:`~fanav_trl.learn.dwbc.DWBCLoss`) updated together, on the critic batch
    (half D_exp, half D_col rows).

    The discriminator step (cross-entropy of ``d = clip(sigmoid(f(s, a, scaled log pi)), 0.1, 0.9)`` with
    the expert rows as positives; ``log pi`` of the current actor, a constant, through
    :func:`~fanav_trl.learn.dwbc.scaled_log_pi`; its Adam steps once every ``discriminator_every``
    updates, the loss is computed at every one), then the actor step on the
    same rows with :func:`~fanav_trl.learn.dwbc.dwbc_weights` of the stepped discriminator: the mean of
    ``-w log pi`` over the expert rows plus that over the other rows. The clip passes no gradient
    outside ``[0.1, 0.9]``, as ``torch.clamp`` does.
    """

    def __init__(self, actor_params, *, disc_params, alpha: float, eta: float, pu_learning: bool,
                 discriminator_lr: float, act_dim: int, actor_lr: float | None = None,
                 discriminator_every: int = 1, **kw):  # fmt: skip
        self.alpha, self.eta, self.pu_learning = float(alpha), float(eta), bool(pu_learning)
        self.act_dim, self.discriminator_every = int(act_dim), int(discriminator_every)
        super().__init__(actor_params, **kw)
        if actor_lr is not None:  # before the first step: the fast Adam path reads the group's lr then
            for group in self.opt["actor"].param_groups:
                group["lr"] = float(actor_lr)
        self.disc = _on(stack_linear(disc_params, None), self.device)
        self.opt["discriminator"] = _adam(self.disc, float(discriminator_lr))
        self.dtypes["disc"] = layer_dtypes(self.disc, self.lowp_dtype, self.device)
        self.first_bad["loss_discriminator"] = torch.zeros(self.K, dtype=torch.int64, device=self.device)

    @classmethod
    def _extra_from_runs(cls, runs) -> dict:
        loss = runs[0].loss
        return dict(
            disc_params=[flat_params(r.loss.discriminator_network_params) for r in runs],
            alpha=loss.alpha,
            eta=loss.eta,
            pu_learning=loss.pu_learning,
            discriminator_lr=runs[0].optim["discriminator"].param_groups[0]["lr"],
            act_dim=len(runs[0].cfg.action_low),
            actor_lr=runs[0].optim["actor"].param_groups[0]["lr"],
            discriminator_every=int(getattr(runs[0].cfg, runs[0].spec.phase_every["discriminator"])),
        )

    def _pairs(self, loss) -> list:
        return super()._pairs(loss) + [(self.disc, loss.discriminator_network_params, None)]

    def _discriminate(self, disc, sa, log_prob, keep: bool = False):
        """(``sigmoid`` of the logit, ``d`` clipped to ``D_CLIP``, saved) on ``cat(s, a, scaled log pi)``."""
        x = torch.cat([sa, scaled_log_pi(log_prob, self.act_dim).unsqueeze(-1)], -1)
        logit, saved = mlp_forward(disc, self.dtypes["disc"], x, keep=keep)
        sig = torch.sigmoid(logit.squeeze(-1))
        return sig, sig.clamp(*D_CLIP), saved

    @staticmethod
    def _set_means(is_exp: Tensor, dtype) -> tuple[Tensor, Tensor]:
        """Per-row factors of the expert-set and other-set means (``1 / n`` on the set's rows, else 0)."""
        e = is_exp.to(dtype)
        o = 1.0 - e
        tiny = torch.finfo(dtype).tiny
        return e / e.sum(-1, keepdim=True).clamp_min(tiny), o / o.sum(-1, keepdim=True).clamp_min(tiny)

    def _cross_entropy(self, d, is_exp):
        """The discriminator's loss [K] at clipped outputs ``d``, and its derivatives in ``d`` per row."""
        me, mo = self._set_means(is_exp, d.dtype)
        if self.pu_learning:
            pos, d_pos = self.eta * (torch.log(1.0 - d) - torch.log(d)), -self.eta / (d * (1.0 - d))
        else:
            pos, d_pos = -torch.log(d), -1.0 / d
        neg, d_neg = -torch.log(1.0 - d), 1.0 / (1.0 - d)
        return (me * pos).sum(-1) + (mo * neg).sum(-1), me * d_pos + mo * d_neg

    def _discriminator_phase(self, actor, disc, sa, obs, u, logdet, is_exp):
        """Cross-entropy of the discriminator: (loss [K], discriminator gradients, and the actor's
        ``log pi`` with what its backward needs, which the actor step reuses: its parameters have not
        moved in between)."""
        log_prob, ctx = self._log_prob(actor, obs, u, logdet)
        sig, d, saved = self._discriminate(disc, sa, log_prob, keep=True)
        loss, d_loss = self._cross_entropy(d, is_exp)
        inside = (sig >= D_CLIP[0]) & (sig <= D_CLIP[1])
        g = torch.where(inside, d_loss * sig * (1.0 - sig), 0.0)
        return loss, mlp_backward(saved, g.unsqueeze(-1)), log_prob, ctx

    def _discriminator_eval_phase(self, actor, disc, sa, obs, u, logdet, is_exp):
        """An update where the discriminator does not step: (its loss [K], its clipped outputs ``d``, the
        actor's ``log pi`` and what its backward needs); no discriminator gradient is computed."""
        log_prob, ctx = self._log_prob(actor, obs, u, logdet)
        _, d, _ = self._discriminate(disc, sa, log_prob)
        return self._cross_entropy(d, is_exp)[0], d, log_prob, ctx

    def _weighted_bc(self, d, log_prob, ctx, is_exp):
        """``mean_exp(-w log pi) + mean_col(-w log pi)`` at discriminator outputs ``d``: (loss [K], mean
        -log pi [K], actor gradients)."""
        me, mo = self._set_means(is_exp, d.dtype)
        c = dwbc_weights(d, is_exp, alpha=self.alpha, eta=self.eta) * (me + mo)
        loss = -(c * log_prob).sum(-1)
        return loss, -log_prob.mean(-1), self._log_prob_backward(ctx, c.unsqueeze(-1))

    def _dwbc_actor_phase(self, disc, sa, log_prob, ctx, is_exp):
        """The weighted BC step after a discriminator step: ``d`` of the stepped discriminator."""
        _, d, _ = self._discriminate(disc, sa, log_prob)
        return self._weighted_bc(d, log_prob, ctx, is_exp)

    def _eager_phases(self) -> dict:
        return {"discriminator": self._discriminator_phase, "dwbc_actor": self._dwbc_actor_phase,
                "discriminator_eval": self._discriminator_eval_phase, "weighted_bc": self._weighted_bc}  # fmt: skip

    def step(self, mix: Batch | None, act: Batch | None) -> dict[str, Tensor]:
        """The discriminator step, then the actor step, both on ``mix`` (``act`` must be None)."""
        if mix is None or act is not None:
            raise ValueError("the DWBC update takes one batch (the critic batch, actor_data='critic') and no "
                             "actor batch")  # fmt: skip
        self.step_count += 1
        args = (mix.sa, mix.obs, mix.u, mix.logdet, mix.is_exp)
        if int(self.step_count) % self.discriminator_every == 0:
            ld, gd, log_prob, ctx = self._run_phase("discriminator", self.actor, self.disc, *args)
            self._adam_step("discriminator", gd)
            la, ent, ga = self._run_phase("dwbc_actor", self.disc, mix.sa, log_prob, ctx, mix.is_exp)
        else:  # the discriminator stands: its outputs serve the weights as they are, no gradient for it
            ld, d, log_prob, ctx = self._run_phase("discriminator_eval", self.actor, self.disc, *args)
            la, ent, ga = self._run_phase("weighted_bc", d, log_prob, ctx, mix.is_exp)
        self._adam_step("actor", ga)
        if self.device.type == "cpu" and int(self.step_count) % DENORMAL_FLUSH_EVERY == 0:
            self.flush_denormal_moments()
        self._track("loss_discriminator", ld)
        self._track("loss_actor", la)
        return {"loss_discriminator": ld, "loss_actor": la, "entropy": ent}

    def flops_per_step(self, batch_size: int) -> int:
        aw = [self.actor[0].shape[1]] + [w.shape[2] for w in self.actor[::2]]
        dw = [self.disc[0].shape[1]] + [w.shape[2] for w in self.disc[::2]]
        actor = self.K * mlp_flops(aw, batch_size, backward=True)  # one forward, shared by both steps
        # per update on average: the discriminator's forward; at one update in N also its backward and the
        # forward of the stepped discriminator for the weights
        disc = mlp_flops(dw, batch_size) + mlp_flops(dw, batch_size, backward=True) / self.discriminator_every
        return actor + int(self.K * disc)



def _scale_mapping(actor) -> dict:
    """The actor's NormalParamExtractor constants: scale = max(softplus(x + bias) + min, lb)."""
    from tensordict.nn.distributions import NormalParamExtractor

    for m in actor.modules():
        if isinstance(m, NormalParamExtractor):
            sm = m.scale_mapping
            bias, lo = getattr(sm, "bias", None), getattr(sm, "min_val", None)
            if bias is None or lo is None:
                break
            return {"scale_bias": float(bias), "scale_min": float(lo), "scale_lb": float(m.scale_lb)}
    raise ValueError("the fused update needs an actor from fanav_trl.learn.models.make_actor (biased_softplus scale)")
