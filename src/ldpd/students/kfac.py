"""K-FAC natural-gradient optimiser for MAACKTR (ACKTR, Wu et al. 2017).

A self-contained re-implementation of the optimiser used by ACKTR, modelled on
the well-known ``a2c_ppo_acktr/algo/kfac.py`` of ikostrikov/pytorch-a2c-ppo-acktr-gail,
adapted to multi-agent training with parameter sharing and agent masks.

Only ``nn.Linear`` layers are preconditioned.  For a Linear layer with weight
``W`` (out x in) and optional bias ``b`` the Fisher block of ``theta = [W | b]``
(row-major, shape out x (in+1)) is approximated by ``G (x) A`` with

* ``A = E_rows[a a^T]``, ``a = [x, 1]`` the layer input with the homogeneous
  coordinate appended when the layer has a bias (shape (in+1) x (in+1));
* ``G = E_rows[d d^T]``, ``d = dL_row / ds`` the per-row gradient of the
  *per-row* sampled log-likelihood w.r.t. the pre-activation ``s = W x + b``
  (shape out x out).

"Rows" are all leading dimensions of the layer input flattened together, e.g.
``[batch, n_agents, features]`` gives ``batch * n_agents`` rows; rows whose mask
entry is False are excluded from both expectations.

Normalisation convention (same as the reference implementation): autograd gives
the gradient ``g_i`` of a loss that is a *mean* over rows, i.e.
``g_i = d_i / n``.  The hook therefore rescales by ``s`` (the number of valid
rows ``n`` of that layer call, unless ``grad_scale`` is given) and computes

    A = sum_valid a a^T / n,          G = s^2 * sum_valid g g^T / n,

which, for ``s = n``, equals ``sum_valid d d^T / n`` -- the expectation of the
per-row outer product, exactly what the reference computes for an unmasked
batch (``g_ = g * batch_size; G = g_^T (g_ / batch_size)``).  If one layer is
called several times during one recorded backward (or several recorded
backwards happen inside one ``record_stats`` block) the sums and the row counts
are accumulated before dividing.

Running averages: the first batch of statistics *initialises* ``A`` and ``G``
(so after one ``record_stats`` the factors are exact for that batch, for any
``stat_decay``); later batches update ``X <- stat_decay * X + (1 - stat_decay) * X_batch``.

Hooks: instead of a full-backward hook (which cannot tell which call of a
module a gradient belongs to when the module is applied several times in one
graph, and which breaks with a following ``inplace=True`` activation) a forward
hook attaches a tensor hook to each Linear output, capturing that call's input.
This is done only while grad mode is on, so rollouts under ``torch.no_grad`` pay
nothing; the tensor hooks compute statistics only inside ``record_stats``.

Parameters swapped in at call time (TorchRL ``MultiAgentMLP(share_params=True)``
keeps its parameters in a ``TensorDictParams`` and calls an empty ``MLP`` through
``to_module``) are supported: such a parameter is bound to the Linear layer
that uses it at the first recorded forward.  Per-agent stacked parameters
(``share_params=False``, evaluated under ``vmap``) are not supported.
"""

from __future__ import annotations

import contextlib
import weakref
from collections.abc import Iterator
from functools import partial
from typing import Any

import torch
from tensordict.nn import TensorDictParams
from torch import Tensor, nn

__all__ = ["KFACOptimizer"]

_EIG_FLOOR = 0.0  # eigenvalues are clamped to >= this (negative ones are round-off)


def _is_tensordict_params(module: nn.Module) -> bool:
    return isinstance(module, TensorDictParams)


def _is_batched(x: Tensor) -> bool:
    try:
        return bool(torch._C._functorch.is_batchedtensor(x))
    except Exception:  # pragma: no cover
        return False


def _sym_eig(m: Tensor) -> tuple[Tensor, Tensor]:
    """Eigen-decomposition of a symmetric PSD matrix in float64, cast back."""
    md = m.detach().to(torch.float64)
    md = 0.5 * (md + md.T)
    try:
        d, q = torch.linalg.eigh(md)
    except RuntimeError:  # torch.linalg.LinAlgError subclasses RuntimeError
        jitter = 1e-10 * max(float(md.diagonal().abs().mean()), 1.0)
        d, q = torch.linalg.eigh(md + jitter * torch.eye(md.shape[0], dtype=md.dtype, device=md.device))
    d = d.clamp_min(_EIG_FLOOR)
    return d.to(m.dtype), q.to(m.dtype)


class _ForwardHook:
    """Forward hook holding only a weak reference to its optimiser.

    Deep-copying or pickling a model that carries the hook (target networks, evaluation
    copies, ``torch.save(model)``) then neither drags the optimiser along nor breaks; the copy's
    hook is inert (it does not know the copied parameters).
    """

    def __init__(self, opt: "KFACOptimizer", name: str) -> None:
        self._ref = weakref.ref(opt)
        self.name = name

    def __call__(self, module: nn.Module, inputs: tuple[Any, ...], output: Any) -> None:
        opt = self._ref() if self._ref is not None else None
        if opt is not None:
            opt._forward_hook(module, inputs, output, self.name)

    def __deepcopy__(self, memo: dict) -> "_ForwardHook":
        return self

    def __getstate__(self) -> dict:
        return {"name": self.name}

    def __setstate__(self, state: dict) -> None:
        self.name = state["name"]
        self._ref = None


class KFACOptimizer(torch.optim.Optimizer):
    """K-FAC optimiser with ACKTR's KL trust region, for models built of ``nn.Linear``.

    Args:
        model: module whose ``nn.Linear`` layers are preconditioned.  Hooks are
            registered on every ``nn.Linear`` inside it.
        lr: learning rate ``eta`` used by the KL clip and the update.  As in the
            reference, the momentum SGD that applies the update runs with
            ``lr * (1 - momentum)``, so the steady-state step is ``lr * nu * v``.
        momentum: heavy-ball momentum (0 disables it).
        stat_decay: running-average decay of the factors (first batch initialises).
        damping: Tikhonov damping ``lambda`` added to the Kronecker eigenvalues:
            ``v = Qg [(Qg^T grad Qa) / (dg dA^T + lambda + weight_decay)] Qa^T``.
        kl_clip: trust region ``delta``: ``nu = min(1, sqrt(delta / (lr^2 sum v.grad)))``.
        weight_decay: L2 added to the gradient before preconditioning (also added
            to the damping, as in the reference).
        Ts: statistics period: ``record_stats`` records only when
            ``steps % Ts == 0`` (``steps`` = number of ``step()`` calls so far).
        Tf: inversion period: eigen-decompositions are refreshed when
            ``steps % Tf == 0`` (hence always on the first step).
        unsupported: what to do with trainable parameters that do not belong to
            an ``nn.Linear``: ``"error"`` (default) raises a ``ValueError`` naming
            the layer; ``"sgd"`` updates them with plain momentum SGD on the raw
            gradient (same lr/momentum, not preconditioned, not counted in and
            not scaled by the KL clip).
    """

    def __init__(
        self,
        model: nn.Module,
        lr: float = 0.25,
        momentum: float = 0.9,
        stat_decay: float = 0.99,
        damping: float = 1e-2,
        kl_clip: float = 1e-3,
        weight_decay: float = 0.0,
        Ts: int = 1,
        Tf: int = 10,
        unsupported: str = "error",
    ) -> None:
        if not isinstance(model, nn.Module):
            raise TypeError(f"KFACOptimizer needs an nn.Module, got {type(model).__name__}")
        if lr <= 0:
            raise ValueError(f"lr must be > 0, got {lr}")
        if not 0.0 <= momentum < 1.0:
            raise ValueError(f"momentum must be in [0, 1), got {momentum}")
        if not 0.0 <= stat_decay < 1.0:
            raise ValueError(f"stat_decay must be in [0, 1), got {stat_decay}")
        if damping < 0 or kl_clip <= 0 or weight_decay < 0:
            raise ValueError("damping and weight_decay must be >= 0 and kl_clip > 0")
        if int(Ts) < 1 or int(Tf) < 1:
            raise ValueError(f"Ts and Tf must be >= 1, got Ts={Ts}, Tf={Tf}")
        if unsupported not in ("error", "sgd"):
            raise ValueError(f"unsupported must be 'error' or 'sgd', got {unsupported!r}")

        self.Ts = int(Ts)
        self.Tf = int(Tf)
        self.unsupported = unsupported

        # id(weight) -> (module name, weight, bias or None) for K-FAC layers.
        self._layers: dict[int, tuple[str, Tensor, Tensor | None]] = {}
        # id(param) -> param, parameters that may be bound at call time (TensorDictParams).
        self._deferred: dict[int, Tensor] = {}
        # id(param) -> owner description, for the error message of unbound deferred params.
        self._owner: dict[int, str] = {}
        self._sgd_ids: set[int] = set()

        params: list[Tensor] = []
        seen: set[int] = set()
        linear_modules: list[tuple[str, nn.Linear]] = []
        for mname, module in model.named_modules():
            if isinstance(module, nn.Linear):
                linear_modules.append((mname, module))
            own = [(pn, p) for pn, p in module.named_parameters(recurse=False) if p.requires_grad]
            if not own:
                continue
            label = f"{mname or '<root>'} ({type(module).__name__})"
            if isinstance(module, nn.Linear):
                extra = [pn for pn, _ in own if pn not in ("weight", "bias")]
                if extra or "weight" not in dict(own):
                    raise ValueError(
                        f"KFACOptimizer: nn.Linear subclass {label} has parameters {[pn for pn, _ in own]}; "
                        "only plain 'weight'/'bias' Linear layers are supported"
                    )
                w = module.weight
                if isinstance(w, nn.parameter.UninitializedParameter):
                    raise ValueError(
                        f"KFACOptimizer: {label} is uninitialised (Lazy module); run one forward pass first"
                    )
                b = module.bias if (module.bias is not None and module.bias.requires_grad) else None
                if id(w) in self._layers:
                    raise ValueError(f"KFACOptimizer: weight of {label} is shared with another Linear (tied weights)")
                self._layers[id(w)] = (mname, w, b)
                for _, p in own:
                    if id(p) not in seen:
                        seen.add(id(p))
                        params.append(p)
            elif _is_tensordict_params(module):
                for pn, p in own:
                    if p.dim() not in (1, 2):
                        raise ValueError(
                            f"KFACOptimizer: parameter '{pn}' of {label} has shape {tuple(p.shape)}; stacked "
                            "per-agent parameters (e.g. MultiAgentMLP(share_params=False), run under vmap) "
                            "are not supported -- use share_params=True"
                        )
                    if id(p) not in seen:
                        seen.add(id(p))
                        params.append(p)
                        self._deferred[id(p)] = p
                        self._owner[id(p)] = f"'{pn}' of {label}"
            else:
                names = [pn for pn, _ in own]
                if unsupported == "error":
                    raise ValueError(
                        f"KFACOptimizer: layer {label} has trainable parameters {names} but only nn.Linear "
                        "is supported; freeze them, restructure the model, or pass unsupported='sgd' to "
                        "update them with plain momentum SGD"
                    )
                for _, p in own:
                    if id(p) not in seen:
                        seen.add(id(p))
                        params.append(p)
                        self._sgd_ids.add(id(p))
        if not params:
            raise ValueError("KFACOptimizer: the model has no trainable parameters")
        if not linear_modules:
            raise ValueError("KFACOptimizer: the model contains no nn.Linear layer")

        defaults = dict(
            lr=lr,
            momentum=momentum,
            stat_decay=stat_decay,
            damping=damping,
            kl_clip=kl_clip,
            weight_decay=weight_decay,
        )
        super().__init__(params, defaults)
        if len(self.param_groups) != 1:  # pragma: no cover
            raise RuntimeError("KFACOptimizer supports a single parameter group")

        self._steps = 0
        self._recording = False
        self._mask: Tensor | None = None
        self._grad_scale: float | None = None
        self._acc: dict[int, list[Any]] = {}
        self.last_step_stats: dict[str, Any] = {}

        self._handles = [
            module.register_forward_hook(_ForwardHook(self, mname)) for mname, module in linear_modules
        ]

    # ------------------------------------------------------------------ hooks
    def _forward_hook(self, module: nn.Module, inputs: tuple[Any, ...], output: Any, name: str) -> None:
        if not torch.is_grad_enabled() or not isinstance(output, Tensor) or not output.requires_grad:
            return
        if not inputs or not isinstance(inputs[0], Tensor):
            return
        x = inputs[0]
        if _is_batched(x) or _is_batched(output):
            return
        w = getattr(module, "weight", None)
        if w is None:
            return
        key = id(w)
        if key not in self._layers:
            if key not in self._deferred:
                return  # e.g. functional_call with tensors this optimiser does not own
            b = getattr(module, "bias", None)
            if b is not None and id(b) not in self._deferred:
                return
            self._bind(name, w, b)
        output.register_hook(partial(self._grad_hook, key=key, x=x.detach()))

    def _bind(self, name: str, w: Tensor, b: Tensor | None) -> None:
        if w.dim() != 2 or (b is not None and b.dim() != 1):
            raise ValueError(f"KFACOptimizer: Linear {name} called with non-matrix parameters")
        self._layers[id(w)] = (name, w, b)
        self._deferred.pop(id(w), None)
        if b is not None:
            self._deferred.pop(id(b), None)

    def _row_mask(self, lead: torch.Size, key: int) -> Tensor | None:
        mask = self._mask
        if mask is None:
            return None
        lead = torch.Size(lead)
        m = mask
        try:
            return torch.broadcast_to(m, lead).reshape(-1)
        except RuntimeError:
            pass
        k = len(lead)
        if m.dim() > k and tuple(m.shape[:k]) == tuple(lead):
            # Layer sees fewer leading dims than the mask (e.g. a centralised critic on
            # [batch, features] with an agent mask [batch, n_agents]): a row is valid if
            # any of the mask entries it covers is valid.
            return m.reshape(*lead, -1).any(dim=-1).reshape(-1)
        raise ValueError(
            f"KFACOptimizer.record_stats: mask of shape {tuple(mask.shape)} does not match the leading "
            f"dims {tuple(lead)} of the input of Linear '{self._layers[key][0]}'"
        )

    def _grad_hook(self, grad: Tensor, key: int, x: Tensor) -> None:
        if not self._recording:
            return
        _, w, b = self._layers[key]
        in_f = x.shape[-1]
        lead = x.shape[:-1]
        a = x.reshape(-1, in_f)
        g = grad.detach().reshape(-1, grad.shape[-1])
        if b is not None:
            a = torch.cat([a, a.new_ones(a.shape[0], 1)], dim=1)
        m = self._row_mask(lead, key)
        if m is None:
            n = torch.tensor(float(a.shape[0]), dtype=a.dtype, device=a.device)
        else:
            m = m.to(device=a.device, dtype=torch.bool)
            mc = m.unsqueeze(1)
            # where() (not multiplication) so that garbage/NaN in padded rows cannot leak in
            a = torch.where(mc, a, a.new_zeros(()))
            g = torch.where(mc, g, g.new_zeros(()))
            n = m.sum().to(a.dtype)
        s = n if self._grad_scale is None else torch.as_tensor(self._grad_scale, dtype=g.dtype, device=g.device)
        aa = a.T @ a
        gg = (g.T @ g) * (s * s)
        acc = self._acc.get(key)
        if acc is None:
            self._acc[key] = [aa, gg, n]
        else:
            acc[0] = acc[0] + aa
            acc[1] = acc[1] + gg
            acc[2] = acc[2] + n

    # ------------------------------------------------------------- statistics
    @property
    def steps(self) -> int:
        """Number of ``step()`` calls so far."""
        return self._steps

    @property
    def stats_due(self) -> bool:
        """Whether ``record_stats`` will record on the current step (``steps % Ts == 0``)."""
        return self._steps % self.Ts == 0

    @contextlib.contextmanager
    def record_stats(self, mask: Tensor | None = None, grad_scale: float | None = None) -> Iterator[bool]:
        """Context for the Fisher backward: Linear-layer backward passes inside it update A and G.

        Args:
            mask: bool tensor broadcastable to the leading dims of the Linear inputs
                (e.g. ``[batch, n_agents]``); False rows are excluded from the factors
                and from the row count.  Non-bool masks are converted with ``!= 0``.
                If a layer has fewer leading dims than the mask and they are a prefix
                of the mask shape, a row counts as valid if any covered entry is True.
            grad_scale: the factor ``s`` turning ``grad_output`` rows into per-row
                gradients (default: the layer call's number of valid rows, correct for
                a loss that is a mean over valid rows; use 1.0 for a summed loss).

        Yields ``True`` if statistics are recorded on this step, ``False`` if skipped
        because of ``Ts`` (the backward then only accumulates ``.grad``).
        """
        if self._recording:
            raise RuntimeError("KFACOptimizer.record_stats is not re-entrant")
        if not self.stats_due:
            yield False
            return
        if mask is not None:
            mask = torch.as_tensor(mask)
            if mask.dtype != torch.bool:
                mask = mask != 0
        self._mask = mask
        self._grad_scale = grad_scale
        self._acc = {}
        self._recording = True
        ok = False
        try:
            yield True
            ok = True
        finally:
            self._recording = False
            self._mask = None
            self._grad_scale = None
            acc, self._acc = self._acc, {}
            if ok:
                self._update_factors(acc)

    @torch.no_grad()
    def _update_factors(self, acc: dict[int, list[Any]]) -> None:
        decay = self.param_groups[0]["stat_decay"]
        for key, (aa, gg, n) in acc.items():
            if float(n) <= 0:
                continue
            w = self._layers[key][1]
            A_new = (aa / n).to(w.dtype)
            G_new = (gg / n).to(w.dtype)
            st = self.state[w]
            if "A" not in st or st["A"].shape != A_new.shape:
                st["A"], st["G"] = A_new, G_new
            else:  # new tensors (no in-place) so earlier state_dict() snapshots stay valid
                st["A"] = decay * st["A"] + (1.0 - decay) * A_new
                st["G"] = decay * st["G"] + (1.0 - decay) * G_new

    def factors(self) -> dict[str, tuple[Tensor, Tensor]]:
        """Current running-average factors ``{linear_module_name: (A, G)}`` (clones).

        ``A`` is (in+1)x(in+1) with the homogeneous coordinate last when the layer has
        a bias, else in x in; ``G`` is out x out.
        """
        out: dict[str, tuple[Tensor, Tensor]] = {}
        for name, w, _ in self._layers.values():
            st = self.state.get(w, {})
            if "A" in st:
                out[name] = (st["A"].clone(), st["G"].clone())
        return out

    # ------------------------------------------------------------------- step
    @torch.no_grad()
    def precondition(self) -> dict[int, Tensor]:
        """Return ``{id(weight): v}`` with ``v = (G (x) A + lambda I)^-1 grad`` (out x (in+1)).

        Refreshes the eigenbases when due (``steps % Tf == 0`` or never computed).
        Used by :meth:`step`; exposed for diagnostics.
        """
        group = self.param_groups[0]
        wd = group["weight_decay"]
        lam = group["damping"] + wd
        refresh = self._steps % self.Tf == 0
        out: dict[int, Tensor] = {}
        for key, (name, w, b) in self._layers.items():
            gw = w.grad
            gb = None if b is None else b.grad
            if gw is None and gb is None:
                continue
            st = self.state[w]
            if "A" not in st:
                raise RuntimeError(
                    f"KFACOptimizer.step: no curvature statistics for Linear '{name}'. Run the Fisher "
                    "backward inside `with opt.record_stats(mask):` before the first step() (and make sure "
                    "this layer takes part in it)."
                )
            gw = torch.zeros_like(w) if gw is None else gw
            if wd:
                gw = gw + wd * w
            mat = gw
            if b is not None:
                gbv = torch.zeros_like(b) if gb is None else gb
                if wd:
                    gbv = gbv + wd * b
                mat = torch.cat([gw, gbv.unsqueeze(1)], dim=1)
            if refresh or "QA" not in st or st["QA"].shape[0] != st["A"].shape[0]:
                st["dA"], st["QA"] = _sym_eig(st["A"])
                st["dG"], st["QG"] = _sym_eig(st["G"])
            qa, da, qg, dg = st["QA"], st["dA"], st["QG"], st["dG"]
            v1 = qg.T @ mat @ qa
            v2 = v1 / (dg.unsqueeze(1) * da.unsqueeze(0) + lam)
            out[key] = qg @ v2 @ qa.T
        return out

    @torch.no_grad()
    def step(self, closure=None):  # type: ignore[override]
        """Precondition, apply the KL clip, then momentum SGD. Returns ``closure()`` if given."""
        loss = None
        if closure is not None:
            with torch.enable_grad():
                loss = closure()
        self._check_unbound()
        group = self.param_groups[0]
        lr, mom, wd = group["lr"], group["momentum"], group["weight_decay"]
        kl_clip = group["kl_clip"]

        vs = self.precondition()
        vg = None
        for key, v in vs.items():
            _, w, b = self._layers[key]
            gw = torch.zeros_like(w) if w.grad is None else w.grad
            if wd:
                gw = gw + wd * w
            term = (v[:, : w.shape[1]] * gw).sum()
            if b is not None:
                gb = torch.zeros_like(b) if b.grad is None else b.grad
                if wd:
                    gb = gb + wd * b
                term = term + (v[:, -1] * gb).sum()
            vg = term if vg is None else vg + term
        if vg is None:
            nu = None
        else:
            vg = vg * (lr * lr)
            # nu = min(1, sqrt(kl_clip / vg)); no host sync, vg <= 0 (zero grads) -> 1
            safe = torch.where(vg > 0, vg, torch.ones_like(vg))
            nu = torch.where(vg > 0, torch.sqrt(kl_clip / safe).clamp(max=1.0), torch.ones_like(vg))
        self.last_step_stats = {"vg_sum": vg, "nu": nu}

        eff_lr = lr * (1.0 - mom)
        updates: list[tuple[Tensor, Tensor]] = []
        for key, v in vs.items():
            _, w, b = self._layers[key]
            v = v * nu
            updates.append((w, v[:, : w.shape[1]]))
            if b is not None:
                updates.append((b, v[:, -1]))
        for group_p in group["params"]:
            if id(group_p) in self._sgd_ids and group_p.grad is not None:
                d = group_p.grad + wd * group_p if wd else group_p.grad
                updates.append((group_p, d))
        for p, d in updates:
            st = self.state[p]
            if mom:
                buf = st.get("momentum_buffer")
                buf = d.clone() if buf is None else mom * buf + d
                st["momentum_buffer"] = buf
                d = buf
            p.add_(d, alpha=-eff_lr)
        self._steps += 1
        return loss

    def _check_unbound(self) -> None:
        for key, p in self._deferred.items():
            if p.grad is not None and key not in self._sgd_ids:
                if self.unsupported == "sgd":
                    self._sgd_ids.add(key)
                    continue
                raise RuntimeError(
                    f"KFACOptimizer.step: parameter {self._owner.get(key, '?')} received a gradient but was "
                    "never used as the weight/bias of an nn.Linear in a forward pass with grad enabled; "
                    "only nn.Linear layers are supported (or pass unsupported='sgd')"
                )

    # ------------------------------------------------------------ persistence
    def _param_index(self) -> dict[int, int]:
        return {id(p): i for i, p in enumerate(self.param_groups[0]["params"])}

    def state_dict(self) -> dict[str, Any]:  # type: ignore[override]
        sd = super().state_dict()
        idx = self._param_index()
        bindings = [
            [idx[key], -1 if b is None else idx[id(b)], name]
            for key, (name, _, b) in self._layers.items()
            if key in idx
        ]
        sd["kfac"] = {"steps": self._steps, "Ts": self.Ts, "Tf": self.Tf, "bindings": bindings,
                      "sgd": sorted(idx[k] for k in self._sgd_ids if k in idx)}
        return sd

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:  # type: ignore[override]
        state_dict = dict(state_dict)
        extra = state_dict.pop("kfac", None)
        super().load_state_dict(state_dict)
        if extra is None:
            return
        self._steps = int(extra["steps"])
        params = self.param_groups[0]["params"]
        for wi, bi, name in extra.get("bindings", []):
            w = params[wi]
            if id(w) in self._deferred:
                self._bind(name, w, None if bi < 0 else params[bi])
        for i in extra.get("sgd", []):
            self._sgd_ids.add(id(params[i]))

    def remove_hooks(self) -> None:
        """Detach the forward hooks from the model (the optimiser can still step)."""
        for h in self._handles:
            h.remove()
        self._handles = []
