"""The students' algorithms: MAA2C, MAPPO, MAACKTR as small classes over one update routine.

Every algorithm builds its loss (a TorchRL loss module with the keys of the env's agent group
and ``("agents", "alive")`` as the loss mask) and its optimisers; ``Algorithm.update`` is the
one update all share (CleanRL / TorchRL sota style: advantage once per batch, then epochs of
minibatches). The teacher's KL term plugs in through ``ldpd.students.distill.kl_to_teacher``.

Each algorithm's config schema is in ``ldpd.students.config`` (``ALGORITHMS``: name -> (schema, the
class here)); ``make_algorithm(cfg.algo, actor, critic)`` builds the one a run names.

Diagnostics under CleanRL's names are CleanRL's quantities: ``approx_kl`` and ``clipfrac`` are
measured in the minibatch loop, before each optimiser step, against the collection-time
log-probabilities (so the first minibatch of a batch sees ratio 1), and averaged over the
minibatches; ``explained_variance`` compares the values GAE computed before the update with
the value targets. All over alive slots only.
"""

from __future__ import annotations

from contextlib import contextmanager

import torch
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDictBase
from torch import nn
from torchrl.objectives import A2CLoss
from torchrl.objectives.multiagent import MAPPOLoss
from torchrl.objectives.value import MultiAgentGAE

from ldpd.vocab import REGIONAL_REWARD

from .config import ALGORITHMS, algo_config, algo_schema
from .distill import kl_to_teacher
from .kfac import KFACOptimizer
from .networks import ACTOR_KEYS, actor_network

LOSS_KEYS = dict(
    action=ACTOR_KEYS["action"],
    sample_log_prob=ACTOR_KEYS["log_prob"],
    value=ACTOR_KEYS["value"],
    reward=("agents", "reward"),
    done=("agents", "done"),
    terminated=("agents", "terminated"),
    advantage=("agents", "advantage"),
    value_target=("agents", "value_target"),
)
ALIVE = ("agents", "alive")


def prepare_batch(batch: TensorDictBase, reward_scale: float,
                  reward_type: str = "local") -> TensorDictBase:
    """Per-agent done flags (a CAV that crashed or left is terminal for its slot while the
    episode goes on) and the scaled reward the losses train on: each CAV's own (``local``),
    the team's (``global``: the mean over the CAVs acting at that step, given to each of them,
    the env's own team reward) or the env's regional one (``regional``: the mean over itself and
    the CAVs around it, ``ldpd.envs.reward.regional_rewards``). Only the training batch gets
    them: the env itself keeps done at the root."""
    nxt = batch.get("next")
    alive_next = nxt.get(ALIVE).unsqueeze(-1)
    for key in ("done", "terminated"):
        root = nxt.get(key).unsqueeze(-2).expand(alive_next.shape)
        nxt.set(("agents", key), root | ~alive_next)
    reward = nxt.get(("agents", "reward"))
    if reward_type == "regional":
        reward = nxt.get(REGIONAL_REWARD, None)
        if reward is None:
            raise ValueError("algo.reward_type=regional: the batch has no "
                             f"{REGIONAL_REWARD} (build the env with regional_reward=True)")
    elif reward_type == "global":
        acting = batch.get(ALIVE).unsqueeze(-1)  # the slots that acted (the others have 0)
        count = acting.sum(-2, keepdim=True).clamp_min(1)
        team = torch.where(acting, reward, 0.0).sum(-2, keepdim=True) / count
        reward = torch.where(acting, team.expand_as(reward), 0.0)
    elif reward_type != "local":
        raise ValueError(f"algo.reward_type={reward_type!r}: allowed values are local, global, "
                         "regional")
    nxt.set(("agents", "reward"), reward * reward_scale)
    return batch


def explained_variance(value: torch.Tensor, target: torch.Tensor,
                       alive: torch.Tensor) -> float | None:
    """CleanRL's ``1 - Var(target - value) / Var(target)`` over alive slots (value: the
    critic's at collection time, as GAE computed it; target: the value targets); NaN when the
    targets do not vary, None without alive slots."""
    v, y = value.squeeze(-1)[alive], target.squeeze(-1)[alive]
    if v.numel() == 0:
        return None
    var_y = y.var(unbiased=False)
    return float("nan") if var_y == 0 else float(1 - (y - v).var(unbiased=False) / var_y)


class Algorithm:
    """Owns the loss and the optimisers; ``update`` is shared by every algorithm."""

    name = "base"

    def __init__(self, cfg, actor: nn.Module, critic: nn.Module):
        self.cfg = cfg
        self.actor, self.critic = actor, critic
        self.loss_module = self.make_loss()
        self.loss_module.set_keys(**LOSS_KEYS)
        self.loss_module.loss_mask_key = ALIVE  # dead or padded slots never reach a loss
        # value_network=None: the values come from ``critic_values`` (one pass, not two)
        self.gae = MultiAgentGAE(gamma=cfg.gamma, lmbda=cfg.gae_lambda, value_network=None,
                                 average_gae=False)
        self.gae.set_keys(**{k: v for k, v in LOSS_KEYS.items()
                             if k in ("value", "reward", "done", "terminated", "advantage",
                                      "value_target")})
        self.optimizers = self.make_optimizers()

    # -- what an algorithm defines ------------------------------------------------------------
    def make_loss(self):
        raise NotImplementedError

    def make_optimizers(self) -> dict[str, torch.optim.Optimizer]:
        c = self.cfg
        return {
            "actor": torch.optim.RMSprop(self.actor.parameters(), lr=c.lr, eps=c.rms_eps,
                                         alpha=c.rms_alpha),
            "critic": torch.optim.RMSprop(self.critic.parameters(), lr=c.critic_lr,
                                          eps=c.rms_eps, alpha=c.rms_alpha),
        }

    def optimise(self, mb: TensorDictBase, loss: torch.Tensor, seen: dict | None = None) -> None:
        """One step on ``loss``; ``seen``: the networks' outputs in the loss's forward
        (``_outputs_seen``), for an optimiser that needs more than the loss's gradient."""
        for opt in self.optimizers.values():
            opt.zero_grad(set_to_none=True)
        loss.backward()
        nn.utils.clip_grad_norm_(self.actor.parameters(), self.cfg.max_grad_norm)
        nn.utils.clip_grad_norm_(self.critic.parameters(), self.cfg.max_grad_norm)
        for opt in self.optimizers.values():
            opt.step()

    # -- shared -------------------------------------------------------------------------------
    def update(self, batch: TensorDictBase, kl_weight: float = 0.0, epochs: int | None = None,
               minibatches: int | None = None, kl_only_after: int | None = None
               ) -> dict[str, float]:
        """``epochs`` x ``minibatches`` gradient steps on the batch (the algorithm's own by
        default). With ``kl_only_after=n`` the steps after the first n minimise only
        ``kl_weight * KL`` (teaching.extra_steps=kl: they distil, the RL objective keeps n)."""
        batch = prepare_batch(batch, self.cfg.reward_scale, str(self.cfg.reward_type))
        with torch.no_grad():
            self.advantage(batch)  # the critic's values at collection time, before any step
            if self.cfg.normalize_advantage:  # over alive slots only: padding must not shift it
                adv = batch.get(LOSS_KEYS["advantage"])
                alive = batch.get(ALIVE).unsqueeze(-1)
                vals = adv[alive]
                if vals.numel() > 1:
                    adv = torch.where(alive, (adv - vals.mean()) / (vals.std() + 1e-8), 0.0)
                    batch.set(LOSS_KEYS["advantage"], adv)
        # Once GAE has run nothing reads the next step: left out of the minibatches, whose
        # gather it dominated (~15 of 16 ms a permutation of an 800-step hard batch).
        flat = batch.reshape(-1).exclude("next")
        logs: dict[str, list[float]] = {}
        step = 0
        for _ in range(epochs or self.cfg.epochs):
            perm = torch.randperm(flat.shape[0])
            for idx in perm.chunk(minibatches or self.cfg.minibatches):
                mb = flat[idx]
                distil = kl_only_after is not None and step >= kl_only_after and kl_weight > 0
                step += 1
                if distil:  # the actor's KL to the teacher, nothing else
                    with self._outputs_seen() as seen:
                        kl = kl_to_teacher(self.actor, mb)
                    self._log_diagnostics(logs, mb, seen)
                    if kl is not None:  # None: no valid label here (fallbacks, late labels)
                        self.optimise(mb, kl_weight * kl, seen)
                        logs.setdefault("loss_kl_teacher", []).append(float(kl.detach()))
                    continue
                with self._outputs_seen() as seen:
                    out = self.loss_module(mb)
                self._log_diagnostics(logs, mb, seen)  # before this step
                loss = out["loss_objective"] + out["loss_critic"]
                if "loss_entropy" in out.keys():
                    loss = loss + out["loss_entropy"]
                kl = None if kl_weight <= 0 else kl_to_teacher(  # on the loss's own logits
                    self.actor, mb, self.dist_of(mb, seen["logits"]) if "logits" in seen else None)
                if kl is not None:
                    loss = loss + kl_weight * kl
                self.optimise(mb, loss, seen)
                for k in ("loss_objective", "loss_critic", "loss_entropy", "entropy"):
                    if k in out.keys():
                        logs.setdefault(k, []).append(float(out[k].detach()))
                if kl is not None:
                    logs.setdefault("loss_kl_teacher", []).append(float(kl.detach()))
        logs_out = {k: sum(v) / len(v) for k, v in logs.items()}
        ev = explained_variance(flat.get(ACTOR_KEYS["value"]), flat.get(LOSS_KEYS["value_target"]),
                                flat.get(ALIVE))
        if ev is not None:
            logs_out["explained_variance"] = ev
        return logs_out

    @torch.no_grad()
    def advantage(self, batch: TensorDictBase) -> TensorDictBase:
        """GAE's advantages and value targets, from ``critic_values``."""
        self.critic_values(batch)
        return self.gae(batch)

    @torch.no_grad()
    def critic_values(self, batch: TensorDictBase) -> TensorDictBase:
        """The critic's values of every step and of every step's next inputs, written where
        GAE reads them. One pass over the batch, not two (TorchRL's GAE with a value network
        evaluates root and next in full): a step's next inputs are the following step's own
        wherever the episode goes on (the collector copies them over), so only the steps whose
        next inputs differ from the following step's (an episode's end, the batch's last step)
        get a pass of their own, ~2% of the rows. The values are the two-pass ones up to float
        rounding (a product's rows can round differently in a batch of another size)."""
        keys, vkey = self.critic.in_keys, LOSS_KEYS["value"]
        names = [n for n in batch.names]
        t_dim = names.index("time") if "time" in names else batch.ndim - 1
        if t_dim != batch.ndim - 1:
            raise ValueError(f"critic_values: the batch's time dimension must be its last "
                             f"(batch names {names})")
        nxt = batch.get("next")
        value = self.critic(batch.select(*keys)).get(vkey)
        T = batch.shape[-1]
        following = torch.zeros(batch.shape, dtype=torch.bool, device=value.device)
        if T > 1:
            same = torch.ones(batch.shape[:-1] + (T - 1,), dtype=torch.bool, device=value.device)
            for k in keys:
                a, b = nxt.get(k).narrow(t_dim, 0, T - 1), batch.get(k).narrow(t_dim, 1, T - 1)
                same &= (a == b).reshape(*same.shape, -1).all(-1)
            following.narrow(t_dim, 0, T - 1).copy_(same)
        next_value = torch.empty_like(value)
        next_value.narrow(t_dim, 0, T - 1).copy_(value.narrow(t_dim, 1, T - 1))
        own = ~following
        next_value[own] = self.critic(nxt.select(*keys)[own]).get(vkey)
        batch.set(vkey, value)
        nxt.set(vkey, next_value)
        return batch

    @contextmanager
    def _outputs_seen(self):
        """The first output of the actor's network (``"logits"``) and of the critic's
        (``"value"``) inside the block, graph included: the loss's own forward of the
        minibatch, before its step. The diagnostics and K-FAC's Fisher pass reuse them instead
        of running the networks again."""
        seen: dict[str, torch.Tensor] = {}

        def keep(key):
            def hook(module, inputs, output):
                seen.setdefault(key, output)  # returns None: the output itself is unchanged
            return hook

        handles = []
        for key, net in (("logits", actor_network(self.actor)),
                         ("value", getattr(self.critic, "module", None))):
            if isinstance(net, nn.Module):
                handles.append(net.register_forward_hook(keep(key)))
        try:
            yield seen
        finally:
            for h in handles:
                h.remove()

    def dist_of(self, mb: TensorDictBase, logits: torch.Tensor):
        """The actor's own distribution over ``logits`` for the rows of ``mb`` (its action mask
        from ``mb``), without running the actor's network."""
        head = self.actor.module[-1]
        return head.get_dist(mb.select(*head.in_keys, strict=False)
                             .set(ACTOR_KEYS["logits"], logits))

    def _log_diagnostics(self, logs: dict, mb: TensorDictBase, seen: dict) -> None:
        logits = seen.get("logits")
        for k, v in self.policy_diagnostics(
                mb, None if logits is None else logits.detach()).items():
            logs.setdefault(k, []).append(v)

    @torch.no_grad()
    def policy_diagnostics(self, mb: TensorDictBase,
                           logits: torch.Tensor | None = None) -> dict[str, float]:
        """CleanRL's approx_kl (the k3 estimator, ``(ratio - 1) - log ratio``) and, where the
        algorithm clips, clipfrac (``|ratio - 1| > clip_epsilon``), for one minibatch before its
        optimiser step: ``ratio`` is the current policy's probability of the stored action over
        the collection-time one. ``logits``: the current policy's on ``mb`` (from the step's
        own forward), else the actor runs. Alive slots only; {} if the minibatch has none."""
        alive = mb.get(ALIVE)
        if not alive.any():
            return {}
        dist = self.actor.get_dist(mb.clone(False)) if logits is None \
            else self.dist_of(mb, logits)
        new_logp = dist.log_prob(mb.get(ACTOR_KEYS["action"]))
        logratio = (new_logp - mb.get(ACTOR_KEYS["log_prob"]))[alive]
        ratio = logratio.exp()
        out = {"approx_kl": float(((ratio - 1) - logratio).mean())}
        clip = getattr(self.cfg, "clip_epsilon", None)
        if clip is not None:
            out["clipfrac"] = float(((ratio - 1).abs() > clip).float().mean())
        return out

    # -- checkpoints --------------------------------------------------------------------------
    def state_dict(self) -> dict:
        return {"actor": self.actor.state_dict(), "critic": self.critic.state_dict(),
                "optimizers": {k: o.state_dict() for k, o in self.optimizers.items()}}

    def load_state_dict(self, state: dict) -> None:
        self.actor.load_state_dict(state["actor"])
        self.critic.load_state_dict(state["critic"])
        for k, o in self.optimizers.items():
            o.load_state_dict(state["optimizers"][k])


class MAA2C(Algorithm):
    name = "maa2c"

    def make_loss(self):
        return A2CLoss(self.actor, self.critic, entropy_coeff=self.cfg.entropy_coeff,
                       critic_coeff=self.cfg.critic_coeff, loss_critic_type="l2")


class MAPPO(Algorithm):
    name = "mappo"

    def make_loss(self):
        return MAPPOLoss(self.actor, self.critic, clip_epsilon=self.cfg.clip_epsilon,
                         entropy_coeff=self.cfg.entropy_coeff, critic_coeff=self.cfg.critic_coeff,
                         loss_critic_type="l2",
                         normalize_advantage=False)  # done in update(), over alive slots


class MAACKTR(MAA2C):
    """A2C's objective stepped by K-FAC (ACKTR): a sampled-Fisher backward feeds the Kronecker
    factors, then the natural-gradient step with its KL trust region."""

    name = "maacktr"

    def make_optimizers(self):
        k = self.cfg.kfac
        kw = dict(lr=k.lr, momentum=k.momentum, stat_decay=k.stat_decay, damping=k.damping,
                  kl_clip=k.kl_clip, Ts=k.Ts, Tf=k.Tf)
        return {"actor": KFACOptimizer(self.actor, **kw),
                "critic": KFACOptimizer(self.critic, **kw)}

    def optimise(self, mb: TensorDictBase, loss: torch.Tensor, seen: dict | None = None) -> None:
        actor_opt, critic_opt = self.optimizers["actor"], self.optimizers["critic"]
        alive = mb.get(ALIVE)
        if actor_opt.stats_due:
            # Sampled Fisher: actions drawn from the current policy; values plus unit noise.
            # On the loss's own forward when it ran both networks (its graph is kept for the
            # loss's backward), else on a forward of their own: the same numbers either way.
            seen = seen or {}
            if "logits" in seen and "value" in seen:
                dist = self.dist_of(mb, seen["logits"])
                value = seen["value"].squeeze(-1)
            else:
                td = mb.clone(False)
                dist = self.actor.get_dist(td)
                value = self.critic(td).get(ACTOR_KEYS["value"]).squeeze(-1)
            sampled = dist.sample()
            logp = dist.log_prob(sampled)
            n = alive.sum().clamp_min(1)
            pg_fisher = -(torch.where(alive, logp, torch.zeros_like(logp))).sum() / n
            noisy = value.detach() + torch.randn_like(value)
            vf_fisher = ((torch.where(alive, value - noisy, torch.zeros_like(value))) ** 2).sum() / n
            for opt in (actor_opt, critic_opt):
                opt.zero_grad(set_to_none=True)
            with actor_opt.record_stats(mask=alive), critic_opt.record_stats(mask=alive):
                (pg_fisher + vf_fisher).backward(retain_graph=True)
        for opt in (actor_opt, critic_opt):
            opt.zero_grad(set_to_none=True)
        loss.backward()
        nn.utils.clip_grad_norm_(self.actor.parameters(), self.cfg.max_grad_norm)
        nn.utils.clip_grad_norm_(self.critic.parameters(), self.cfg.max_grad_norm)
        actor_opt.step()
        critic_opt.step()


def algorithm_class(name: str) -> type[Algorithm]:
    """The Algorithm class ``ldpd.students.config.ALGORITHMS`` names for ``name``."""
    algo_schema(name)  # an unknown name fails with the allowed ones
    return globals()[ALGORITHMS[name][1]]


def make_algorithm(cfg, actor: nn.Module, critic: nn.Module) -> Algorithm:
    """The algorithm of ``cfg`` (a run's ``algo`` node, its schema's dataclass, or just an
    algorithm name for its defaults) over ``actor`` and ``critic``."""
    if isinstance(cfg, str):
        cfg = algo_config({"name": cfg})
    elif not isinstance(cfg, DictConfig):
        cfg = OmegaConf.structured(cfg)
    return algorithm_class(cfg.name)(cfg, actor, critic)
