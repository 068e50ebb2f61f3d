"""Tests for ldpd.students.kfac.KFACOptimizer (K-FAC + ACKTR trust region).

All networks are tiny and most run in float64 so that factor comparisons can be tight.
"""

from __future__ import annotations

import copy
import io

import pytest
import torch
import torch.nn.functional as F
from torch import nn

from ldpd.students.kfac import KFACOptimizer

torch.set_num_threads(1)


def _mlp(seed: int = 0, dims=(3, 4, 2), dtype=torch.float64, inplace: bool = False) -> nn.Sequential:
    torch.manual_seed(seed)
    layers: list[nn.Module] = []
    for i, (a, b) in enumerate(zip(dims[:-1], dims[1:])):
        layers.append(nn.Linear(a, b))
        if i < len(dims) - 2:
            layers.append(nn.ReLU(inplace=inplace))
    return nn.Sequential(*layers).to(dtype)


def _sample_labels(logits: torch.Tensor, seed: int) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    probs = logits.detach().softmax(-1).reshape(-1, logits.shape[-1])
    return torch.multinomial(probs, 1, generator=gen).reshape(logits.shape[:-1])


def _record(opt, model, x, y, mask=None):
    """One ACKTR-style sampled-Fisher backward (policy term only) inside record_stats."""
    logits = model(x)
    logp = torch.distributions.Categorical(logits=logits).log_prob(y)
    if mask is None:
        fisher_loss = -logp.mean()
    else:
        fisher_loss = -(logp * mask).sum() / mask.sum()
    opt.zero_grad()
    with opt.record_stats(mask=mask) as recorded:
        fisher_loss.backward()
    opt.zero_grad()
    return recorded


def _explicit_factors(model: nn.Sequential, x: torch.Tensor, y: torch.Tensor):
    """Independent oracle for a Linear-ReLU-Linear net: per-sample activations and per-sample
    output gradients of l_i = -log p(y_i | x_i), written out by hand (no hooks, no autograd)."""
    l1, l2 = model[0], model[2]
    s1 = x @ l1.weight.T + l1.bias
    h1 = s1.clamp_min(0)
    s2 = h1 @ l2.weight.T + l2.bias
    d2 = s2.softmax(-1) - F.one_hot(y, s2.shape[-1]).to(s2.dtype)  # dl_i/ds2_i
    d1 = (d2 @ l2.weight) * (s1 > 0).to(s1.dtype)  # dl_i/ds1_i
    ones = torch.ones(x.shape[0], 1, dtype=x.dtype)
    a0 = torch.cat([x, ones], 1)
    a1 = torch.cat([h1, ones], 1)
    n = x.shape[0]
    with torch.no_grad():
        return {
            "0": (a0.T @ a0 / n, d1.T @ d1 / n),
            "2": (a1.T @ a1 / n, d2.T @ d2 / n),
        }


def _close(a, b, rtol=1e-10, atol=1e-12):
    torch.testing.assert_close(a, b, rtol=rtol, atol=atol)


# ----------------------------------------------------------------------------- 1. factors
def test_factors_match_explicit_per_sample_fisher_and_curvlinops():
    """A = E[a a^T] (a with homogeneous 1), G = E[d d^T] (d = per-sample dl/ds) after one batch.

    The first record_stats initialises the running averages, so a single batch gives the exact
    factors for any stat_decay (0.99 here on purpose).

    curvlinops: its MC Fisher draws labels with its own generator, so we draw the labels
    ourselves (from the model's predictive distribution) and hand them to curvlinops as the
    targets of the *empirical* Fisher -- identical definition.  With CrossEntropyLoss(mean) its
    gradient covariance is corrected by num_loss_terms^2 / N_data, i.e. N * sum g g^T for a mean
    loss -- exactly our convention; with separate_weight_and_bias=False its input covariance
    carries the ones column last, like ours.
    """
    curvlinops = pytest.importorskip("curvlinops")
    model = _mlp(0)
    torch.manual_seed(1)
    x = torch.randn(16, 3, dtype=torch.float64)
    y = _sample_labels(model(x), seed=2)
    opt = KFACOptimizer(model, stat_decay=0.99)
    assert _record(opt, model, x, y) is True

    ours = opt.factors()
    oracle = _explicit_factors(model, x, y)
    assert set(ours) == {"0", "2"}
    for name in ours:
        assert ours[name][0].shape == oracle[name][0].shape
        _close(ours[name][0], oracle[name][0])
        _close(ours[name][1], oracle[name][1])

    params = [p for p in model.parameters()]
    op = curvlinops.KFACLinearOperator(
        model,
        nn.CrossEntropyLoss(),
        params,
        [(x, y)],
        fisher_type="empirical",
        separate_weight_and_bias=False,
        check_deterministic=False,
    )
    op.compute_kronecker_factors()
    for name in ours:
        torch.testing.assert_close(ours[name][0], op._input_covariances[name], rtol=1e-5, atol=1e-10)
        torch.testing.assert_close(ours[name][1], op._gradient_covariances[name], rtol=1e-5, atol=1e-10)

    # Public API cross-check: curvlinops' KFAC mat-vec equals G [V_w | v_b] A with our factors.
    torch.manual_seed(3)
    vecs = [torch.randn_like(p) for p in params]
    theirs = op @ torch.cat([v.flatten() for v in vecs])
    mine = []
    for i, name in enumerate(["0", "2"]):
        A, G = ours[name]
        vw, vb = vecs[2 * i], vecs[2 * i + 1]
        out = G @ torch.cat([vw, vb[:, None]], 1) @ A
        mine += [out[:, :-1].flatten(), out[:, -1]]
    torch.testing.assert_close(torch.cat(mine), theirs, rtol=1e-5, atol=1e-10)


def test_running_average_and_hooks_idle_outside_context():
    model = _mlp(0)
    torch.manual_seed(1)
    x1, x2 = torch.randn(8, 3, dtype=torch.float64), torch.randn(8, 3, dtype=torch.float64)
    y1, y2 = _sample_labels(model(x1), 1), _sample_labels(model(x2), 2)
    opt = KFACOptimizer(model, stat_decay=0.75)
    _record(opt, model, x1, y1)
    # A backward outside record_stats must not touch the factors.
    before = opt.factors()
    (-torch.distributions.Categorical(logits=model(x2)).log_prob(y2).mean()).backward()
    after = opt.factors()
    for k in before:
        assert torch.equal(before[k][0], after[k][0]) and torch.equal(before[k][1], after[k][1])
    _record(opt, model, x2, y2)
    e1, e2 = _explicit_factors(model, x1, y1), _explicit_factors(model, x2, y2)
    for k, (A, G) in opt.factors().items():
        _close(A, 0.75 * e1[k][0] + 0.25 * e2[k][0])
        _close(G, 0.75 * e1[k][1] + 0.25 * e2[k][1])


# ----------------------------------------------------------------------------- 2. masking
def test_masked_rows_do_not_contribute():
    model = _mlp(0)
    torch.manual_seed(4)
    B, N = 6, 3
    x = torch.randn(B, N, 3, dtype=torch.float64)
    mask = torch.rand(B, N) > 0.4
    mask[0, 0] = True
    mask[1, 2] = False
    y = _sample_labels(model(x), 5)

    opt = KFACOptimizer(model)
    _record(opt, model, x, y, mask)
    f_ref = opt.factors()

    x_pert = x.clone()
    x_pert[~mask] = 1e3 * torch.randn(int((~mask).sum()), 3, dtype=torch.float64)
    opt2 = KFACOptimizer(model)
    _record(opt2, model, x_pert, y, mask)
    f_pert = opt2.factors()
    for k in f_ref:
        assert torch.equal(f_ref[k][0], f_pert[k][0])
        assert torch.equal(f_ref[k][1], f_pert[k][1])

    # ... and they equal the unmasked factors of the valid rows alone (normalised by #valid rows).
    opt3 = KFACOptimizer(model)
    _record(opt3, model, x[mask], y[mask])
    oracle = _explicit_factors(model, x[mask], y[mask])
    for k, (A, G) in opt3.factors().items():
        _close(f_ref[k][0], A)
        _close(f_ref[k][1], G)
        _close(A, oracle[k][0])
        _close(G, oracle[k][1])


def test_mask_prefix_rule_for_layers_with_fewer_leading_dims():
    """A layer fed [B, F] under an agent mask [B, n]: a row is valid if any agent is."""
    torch.manual_seed(0)
    critic = nn.Linear(4, 1).double()
    x = torch.randn(5, 4, dtype=torch.float64)
    mask = torch.tensor([[1, 0], [0, 0], [1, 1], [0, 1], [0, 0]], dtype=torch.bool)
    opt = KFACOptimizer(critic)
    with opt.record_stats(mask=mask):
        critic(x).pow(2).mean().backward()
    A, _ = opt.factors()[""]
    rows = torch.cat([x, torch.ones(5, 1, dtype=torch.float64)], 1)[mask.any(1)]
    _close(A, rows.T @ rows / rows.shape[0])
    with pytest.raises(ValueError, match="does not match"):
        with opt.record_stats(mask=torch.ones(3, 2, dtype=torch.bool)):
            critic(x).pow(2).mean().backward()


# ----------------------------------------------------------------------------- 6. leading dims
def test_leading_dims_are_flattened():
    model = _mlp(1, dims=(3, 5, 2))
    torch.manual_seed(6)
    B, N = 4, 3
    x = torch.randn(B, N, 3, dtype=torch.float64)
    y = _sample_labels(model(x), 7)
    mask = torch.ones(B, N, dtype=torch.bool)
    mask[2, 1] = False
    opt_a, opt_b = KFACOptimizer(model), KFACOptimizer(model)
    _record(opt_a, model, x, y, mask)
    _record(opt_b, model, x.reshape(B * N, 3), y.reshape(-1), mask.reshape(-1))
    fa, fb = opt_a.factors(), opt_b.factors()
    for k in fa:
        _close(fa[k][0], fb[k][0])
        _close(fa[k][1], fb[k][1])
    assert fa["0"][0].shape == (4, 4) and fa["0"][1].shape == (5, 5)


# ----------------------------------------------------------------------------- 3. step
def _dense_direction(opt, model, damping, weight_decay=0.0):
    """(G (x) A + (damping + wd) I)^-1 vec(grad + wd theta) by a dense solve, per Linear.

    vec is row-major over theta = [W | b] (out x (in+1)), so vec(G X A) = (G (x) A) vec(X)."""
    out = {}
    f = opt.factors()
    for name, mod in model.named_modules():
        if isinstance(mod, nn.Linear):
            A, G = f[name]
            X = torch.cat([mod.weight.grad, mod.bias.grad[:, None]], 1)
            X = X + weight_decay * torch.cat([mod.weight, mod.bias[:, None]], 1).detach()
            lam = damping + weight_decay
            Fd = torch.kron(G, A) + lam * torch.eye(G.shape[0] * A.shape[0], dtype=A.dtype)
            out[name] = torch.linalg.solve(Fd, X.flatten()).reshape(X.shape), X
    return out


@pytest.mark.parametrize(
    "kl_clip, expect_clip, wd", [(1e6, False, 0.0), (1e-4, True, 0.0), (1e6, False, 1e-2)]
)
def test_step_matches_dense_damped_kronecker_inverse_and_kl_clip(kl_clip, expect_clip, wd):
    model = _mlp(2, dims=(3, 4, 2))
    torch.manual_seed(8)
    x = torch.randn(32, 3, dtype=torch.float64)
    y_fisher = _sample_labels(model(x), 9)
    y_true = torch.randint(0, 2, (32,))
    lr, damping = 0.5, 0.05
    opt = KFACOptimizer(model, lr=lr, momentum=0.0, damping=damping, kl_clip=kl_clip, weight_decay=wd)
    _record(opt, model, x, y_fisher)
    F.cross_entropy(model(x), y_true).backward()

    dense = _dense_direction(opt, model, damping, wd)
    vg = lr**2 * sum((v * X).sum() for v, X in dense.values())
    nu = min(1.0, (kl_clip / vg).sqrt().item())
    before = {n: torch.cat([m.weight, m.bias[:, None]], 1).clone() for n, m in model.named_modules() if isinstance(m, nn.Linear)}
    opt.step()

    assert (nu < 1.0) == expect_clip
    torch.testing.assert_close(opt.last_step_stats["vg_sum"], vg, rtol=1e-8, atol=0)
    torch.testing.assert_close(opt.last_step_stats["nu"], torch.tensor(nu, dtype=torch.float64), rtol=1e-8, atol=0)
    for name, mod in model.named_modules():
        if isinstance(mod, nn.Linear):
            after = torch.cat([mod.weight, mod.bias[:, None]], 1)
            v, _ = dense[name]
            torch.testing.assert_close(after - before[name], -lr * nu * v, rtol=1e-7, atol=1e-12)
    # Trust region: the applied (clipped) step satisfies lr^2 nu^2 sum(v.grad) <= kl_clip.
    assert (nu**2) * vg.item() <= kl_clip * (1 + 1e-9)
    if expect_clip:
        assert (nu**2) * vg.item() == pytest.approx(kl_clip, rel=1e-9)


def test_momentum_uses_lr_times_one_minus_momentum_and_inversion_period():
    model = _mlp(3)
    torch.manual_seed(10)
    x = torch.randn(16, 3, dtype=torch.float64)
    y = _sample_labels(model(x), 11)
    opt = KFACOptimizer(model, lr=0.2, momentum=0.9, kl_clip=1e6, Tf=2)
    _record(opt, model, x, y)
    F.cross_entropy(model(x), y).backward()
    v = opt.precondition()
    w = model[0].weight
    w0 = w.detach().clone()
    opt.step()
    torch.testing.assert_close(w - w0, -0.2 * 0.1 * v[id(w)][:, :3])
    q0 = opt.state[w]["QA"].clone()
    # Step 1 (not a multiple of Tf=2): new stats are recorded but the eigenbasis is kept.
    _record(opt, model, 3 * x, y)
    F.cross_entropy(model(x), y).backward()
    opt.step()
    assert torch.equal(opt.state[w]["QA"], q0)
    _record(opt, model, 3 * x, y)
    F.cross_entropy(model(x), y).backward()
    opt.step()  # step 2: refreshed
    assert not torch.equal(opt.state[w]["QA"], q0)


# ----------------------------------------------------------------------------- 4. optimises
def _train(model, x, t, steps, make_opt, kfac: bool):
    opt = make_opt(model)
    losses = []
    for i in range(steps):
        out = model(x)
        loss = F.mse_loss(out, t)
        losses.append(loss.item())
        if kfac:
            # ACKTR value-head Fisher: Gaussian targets = prediction + N(0, 1) noise
            noise = torch.randn(out.shape, generator=torch.Generator().manual_seed(100 + i), dtype=out.dtype)
            fisher_loss = -((out - (out.detach() + noise)) ** 2).mean()
            opt.zero_grad()
            with opt.record_stats():
                fisher_loss.backward(retain_graph=True)
        opt.zero_grad()
        loss.backward()
        opt.step()
    losses.append(F.mse_loss(model(x), t).item())
    return losses


def test_kfac_optimises_ill_conditioned_regression_faster_than_sgd():
    torch.manual_seed(12)
    scales = torch.tensor([5.0, 1.0, 0.2, 0.05])
    x = torch.randn(128, 4) * scales
    t = torch.tanh(x / scales @ torch.randn(4, 1)) + 0.5 * (x / scales)[:, :1]
    base = _mlp(13, dims=(4, 16, 1), dtype=torch.float32)
    kf = _train(copy.deepcopy(base), x, t, 50, lambda m: KFACOptimizer(m, lr=0.25, kl_clip=1e-2, damping=1e-2), True)
    # SGD+momentum at lr=0.1 (the best of 0.005/0.02/0.05/0.1 here) only reaches ~0.21 from 0.42
    sgd = _train(copy.deepcopy(base), x, t, 50, lambda m: torch.optim.SGD(m.parameters(), lr=0.1, momentum=0.9), False)
    assert kf[-1] < 0.25 * kf[0], kf[::10]  # observed 0.42 -> 0.06
    assert kf[-1] < 0.5 * sgd[-1], (kf[-1], sgd[-1])


# ----------------------------------------------------------------------------- 5. state_dict
def _run_steps(model, opt, batches):
    for x, seed in batches:
        logits = model(x)
        y = _sample_labels(logits, seed)
        logp = torch.distributions.Categorical(logits=logits).log_prob(y)
        opt.zero_grad()
        with opt.record_stats():
            (-logp.mean()).backward(retain_graph=True)
        opt.zero_grad()
        F.cross_entropy(logits, (x[:, 0] > 0).long()).backward()
        opt.step()


def test_state_dict_round_trip_gives_identical_next_steps():
    torch.manual_seed(14)
    batches = [(torch.randn(16, 3, dtype=torch.float64), s) for s in range(7)]
    kw = dict(lr=0.25, momentum=0.9, stat_decay=0.9, kl_clip=1e-2, Ts=2, Tf=3)
    model = _mlp(15)
    opt = KFACOptimizer(model, **kw)
    _run_steps(model, opt, batches[:4])  # eigenbases from step 3, next refresh at step 6

    buf = io.BytesIO()
    torch.save({"model": model.state_dict(), "opt": opt.state_dict()}, buf)
    _run_steps(model, opt, batches[4:])

    buf.seek(0)
    ckpt = torch.load(buf, weights_only=False)
    model2 = _mlp(99)  # different init, overwritten by the checkpoint
    model2.load_state_dict(ckpt["model"])
    opt2 = KFACOptimizer(model2, **kw)
    opt2.load_state_dict(ckpt["opt"])
    assert opt2.steps == 4
    _run_steps(model2, opt2, batches[4:])

    assert opt2.steps == opt.steps == 7
    for p1, p2 in zip(model.parameters(), model2.parameters()):
        assert torch.equal(p1, p2)
    for k, (A, G) in opt.factors().items():
        A2, G2 = opt2.factors()[k]
        assert torch.equal(A, A2) and torch.equal(G, G2)


# ----------------------------------------------------------------------------- errors / misc
def test_unsupported_layer_raises_or_uses_sgd():
    model = nn.Sequential(nn.Linear(3, 4), nn.LayerNorm(4), nn.Linear(4, 2))
    with pytest.raises(ValueError, match=r"1 \(LayerNorm\)"):
        KFACOptimizer(model)
    opt = KFACOptimizer(model, unsupported="sgd", momentum=0.0, lr=0.1, kl_clip=1e6)
    x = torch.randn(8, 3)
    with opt.record_stats():
        model(x).pow(2).mean().backward()
    opt.zero_grad()
    model(x).sum().backward()
    g_ln = model[1].weight.grad.clone()
    w_ln = model[1].weight.detach().clone()
    opt.step()
    torch.testing.assert_close(model[1].weight, w_ln - 0.1 * g_ln)


def test_step_without_stats_raises_and_ts_skips():
    model = _mlp(0)
    opt = KFACOptimizer(model, Ts=2)
    model(torch.randn(4, 3, dtype=torch.float64)).sum().backward()
    with pytest.raises(RuntimeError, match="record_stats"):
        opt.step()
    x = torch.randn(4, 3, dtype=torch.float64)
    y = _sample_labels(model(x), 0)
    assert _record(opt, model, x, y) is True
    model(x).sum().backward()
    opt.step()
    A_before = opt.factors()["0"][0]
    assert _record(opt, model, 5 * x, y) is False  # step 1, Ts=2: skipped
    assert torch.equal(opt.factors()["0"][0], A_before)


def test_inplace_activation_and_repeated_module_calls():
    """Tensor hooks on Linear outputs survive ReLU(inplace=True); a module applied twice in one
    graph contributes both calls' rows."""
    model = _mlp(0, inplace=True)
    torch.manual_seed(1)
    x1, x2 = torch.randn(5, 3, dtype=torch.float64), torch.randn(7, 3, dtype=torch.float64)
    y1, y2 = _sample_labels(model(x1), 1), _sample_labels(model(x2), 2)
    opt = KFACOptimizer(model)
    x = torch.cat([x1, x2])
    y = torch.cat([y1, y2])
    _record(opt, model, x, y)
    ref = opt.factors()
    opt2 = KFACOptimizer(model)
    lp1 = torch.distributions.Categorical(logits=model(x1)).log_prob(y1)
    lp2 = torch.distributions.Categorical(logits=model(x2)).log_prob(y2)
    with opt2.record_stats():
        # two separate means: each call's grad_output is 1/n_call per row, rescaled per call
        (-lp1.mean() - lp2.mean()).backward()
    for k, (A, G) in opt2.factors().items():
        _close(A, ref[k][0])
        _close(G, ref[k][1])


def test_torchrl_multiagent_mlp_shared_params():
    """MultiAgentMLP(share_params=True) calls an empty MLP with params swapped in via to_module;
    its factors must equal those of an ordinary Sequential holding the same weights."""
    tr = pytest.importorskip("torchrl.modules")
    torch.manual_seed(0)
    ma = tr.MultiAgentMLP(
        n_agent_inputs=3, n_agent_outputs=2, n_agents=3, centralized=False, share_params=True,
        depth=1, num_cells=4, activation_class=nn.ReLU,
    ).double()
    plain = _mlp(0, dims=(3, 4, 2))
    with torch.no_grad():
        plain[0].weight.copy_(ma.params["0", "weight"])
        plain[0].bias.copy_(ma.params["0", "bias"])
        plain[2].weight.copy_(ma.params["2", "weight"])
        plain[2].bias.copy_(ma.params["2", "bias"])
    x = torch.randn(4, 3, 3, dtype=torch.float64)
    mask = torch.rand(4, 3) > 0.3
    mask[0, 0] = True
    y = _sample_labels(plain(x), 3)
    opt_ma, opt_pl = KFACOptimizer(ma, kl_clip=1e6), KFACOptimizer(plain, kl_clip=1e6)
    for opt, m in ((opt_ma, ma), (opt_pl, plain)):
        _record(opt, m, x, y, mask)
        F.cross_entropy(m(x).reshape(-1, 2), y.reshape(-1)).backward()
    fa, fp = opt_ma.factors(), opt_pl.factors()
    assert set(fa) == {"_empty_net.0", "_empty_net.2"}
    for k in ("0", "2"):
        _close(fa[f"_empty_net.{k}"][0], fp[k][0])
        _close(fa[f"_empty_net.{k}"][1], fp[k][1])
    opt_ma.step()
    opt_pl.step()
    _close(ma.params["2", "weight"].detach(), plain[2].weight.detach())
    _close(ma.params["0", "bias"].detach(), plain[0].bias.detach())
    # resume: bindings of swapped-in params survive a state_dict round trip
    opt_new = KFACOptimizer(ma)
    opt_new.load_state_dict(opt_ma.state_dict())
    assert set(opt_new.factors()) == set(fa)
    with pytest.raises(ValueError, match="share_params"):
        KFACOptimizer(tr.MultiAgentMLP(n_agent_inputs=3, n_agent_outputs=2, n_agents=3, centralized=False,
                                       share_params=False, depth=1, num_cells=4))


def test_model_deepcopy_and_pickle_leave_optimiser_behind():
    model = _mlp(0)
    opt = KFACOptimizer(model)
    clone = copy.deepcopy(model)
    buf = io.BytesIO()
    torch.save(model, buf)  # hooks must be picklable
    x = torch.randn(6, 3, dtype=torch.float64)
    y = _sample_labels(model(x), 0)
    _record(opt, clone, x, y)  # the copy's hooks are inert: nothing recorded
    assert opt.factors() == {}
    _record(opt, model, x, y)
    assert set(opt.factors()) == {"0", "2"}
