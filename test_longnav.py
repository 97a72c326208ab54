"""Tests for longnav.py: each states a claim of the paper or of the design and checks it against an
independent expectation (hand-built layouts, pymunk's own queries, reference estimators written
here from their definitions in the papers), never against the function under test. In
longnav.py's order: the task, the rollout, HAPO, training, then the world and the machinery. The
suite runs on the CPU wherever it runs; the CUDA checks alone choose CUDA."""
import contextlib
import copy
import dataclasses
import json
import math
import multiprocessing
import os
import re
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
import zlib
from collections import deque

import numpy as np
import pymunk
import pytest
import torch

import longnav as L


# ============================================================ 1. the task (Sec. III-A)
# NavEnv against the formulas: the dense reward, success and SPL along a walk made here, the
# step budget, bad actions; the held-out set's horizon bins and houses.
def _walk_to_goal(seed):
    env = L.NavEnv()
    env.reset(seed)
    d, pos, rewards, done = [env.d], [env.body.pos], [], False
    while not done:
        a = L.greedy_action(env.body, env.grid, env.goal, 0.5)
        _, r, te, tr, info = env.step(a)
        d.append(float(env.grid.lookup(env.goal, [env.body.pos])[0]))
        pos.append(env.body.pos)
        rewards.append(r)
        done = te or tr
    return env, np.array(d), np.array(pos), np.array(rewards), info


def test_reward_and_spl_match_the_formulas():
    env, d, pos, rewards, info = _walk_to_goal(1_000_031)
    assert info["success"] and d[-1] <= L.SUCCESS_M
    p = np.linalg.norm(np.diff(pos, axis=0), axis=1).sum()          # path actually walked
    l = d[0] - L.SUCCESS_M                                           # shortest path into the region
    spl = l / max(p, l)
    assert info["spl"] == pytest.approx(spl, rel=1e-9) and 0 < spl <= 1
    expect = -(d[1:] - d[:-1]) - 0.01
    expect[-1] += 2.5 * spl
    np.testing.assert_allclose(rewards, expect, atol=1e-9)
    # telescoping: the return is the progress made, minus the slack, plus the bonus
    assert rewards.sum() == pytest.approx(d[0] - d[-1] - 0.01 * len(rewards) + 2.5 * spl)


def test_stop_outside_the_success_region_fails():
    env = L.NavEnv()
    obs, info = env.reset(1_000_032)
    assert info["distance"] > L.SUCCESS_M
    _, r, te, tr, info = env.step(L.STOP)
    assert te and not tr and not info["success"] and info["spl"] == 0
    assert r == pytest.approx(-0.01)


def test_truncation_at_the_step_budget():
    env = L.NavEnv(max_steps=5)
    env.reset(1_000_033)
    for k in range(5):
        _, r, te, tr, info = env.step(L.LEFT)
    assert tr and not te and not info["success"] and r == pytest.approx(-0.01)


def test_bad_actions_and_steps_after_the_end_raise_clear_errors():
    env = L.NavEnv()
    env.reset(1_000_034)
    for bad in (4, -1, "MOVE_FORWARD", 1.0, None):
        with pytest.raises(ValueError, match="action must be"):
            env.step(bad)
    env.step(L.STOP)
    with pytest.raises(RuntimeError, match="after the episode ended"):
        env.step(L.FORWARD)
    with pytest.raises(RuntimeError, match="after the episode ended"):
        L.NavEnv().step(L.FORWARD)


def test_reward_stays_finite_where_the_grid_sees_no_free_cell():
    env = L.NavEnv()
    env.reset(1_000_917)
    # a 0.45 m gap between furniture, found by a random walk
    x, y = 15.592506350946113, 6.989926641600181
    assert np.isinf(env.grid.lookup(env.goal, [(x, y)])[0])
    env.body.place(x, y, 0)
    _, r, *_ = env.step(L.LEFT)
    assert r == pytest.approx(-0.01) and np.isfinite(env.d)


def test_default_evaluation_set_covers_the_three_horizon_bins():
    """The 200 held-out episodes' oracle horizons, binned here by the paper's thresholds: 41
    under 50 steps, 114 of 50-200, 45 beyond 200 (counted once, when this test was written: a
    change to the houses, the starts or the oracle moves them); horizon_bin bins them alike, the
    edges 50 and 200 (both in the set) included."""
    horizons = [L.episode(s)[5] for s in range(L.EVAL_SEEDS, L.EVAL_SEEDS + 200)]
    bins = ["<50" if h < 50 else "50-200" if h <= 200 else ">200" for h in horizons]
    assert [bins.count(b) for b in ("<50", "50-200", ">200")] == [41, 114, 45]
    assert 50 in horizons and 200 in horizons                  # the edges are exercised
    assert [L.horizon_bin(h) for h in horizons] == bins

    def house(seed):  # an episode's house is the first draw of its seed's generator
        return L.make_house(np.random.default_rng(seed))
    assert house(L.EVAL_SEEDS + 7) == L.episode(L.EVAL_SEEDS + 7)[0]
    train = {house(s) for s in range(L.TRAIN_SEEDS, L.TRAIN_SEEDS + 20)}
    assert not train & {house(s) for s in range(L.EVAL_SEEDS, L.EVAL_SEEDS + 20)}


# ============================================================ 2. the rollout (Sec. III-B, IV-A)
# The multi-turn policy against its plain form, the cached rollout against one causal pass,
# pruning against Eq. (6) written out, the sampler against pi, RoPE's relative scores.

# ------------------------------------------------------------ policy, KV cache (Eq. 2, 7)
def _walker(seed=0, stop=-3.0):
    """An untrained policy that seldom stops, so rollouts are long and ragged."""
    torch.manual_seed(seed)
    pol = L.Policy()
    with torch.no_grad():
        pol.head.bias[L.STOP] = stop
    return pol


def _onepass_logp(pol, eps):
    with torch.no_grad():
        logits, is_act, _ = pol(eps)
    logits, is_act = logits.cpu(), is_act.cpu()
    acts = torch.as_tensor(np.concatenate([e["actions"] for e in eps]))
    return torch.log_softmax(logits[is_act], -1).gather(1, acts[:, None])[:, 0]


def test_policy_step_computes_the_plain_conversation_at_every_step():
    """Eq. (2) and (7) plainly (Policy.conversation: the growing list of tokens, one causal pass
    over all of it each step) give the logits the cached, batched, padded Policy.step gives as
    the rollout drives it: seven episodes on three rows, each row taking the next episode when its
    own ends, often in the same house (rows reused), with pruning on. The two share the
    transformer's weights and blocks: what this checks is the cache, its masks and positions, the
    padding and the rows' resets."""
    pol = _walker(5)
    calls, real = [], pol.step

    def step(cache, feats, prev, t, keep, cat, live):
        logits = real(cache, feats, prev, t, keep, cat, live)
        calls.append((t.clone(), live.clone(), logits))
        return logits
    pol.step = step
    eps = L.rollout(pol, [1_000_530] * 4 + [1_000_531] * 3, range(7), 45, L.Config().delta,
                    rows=3, record=True)
    assert len({len(e["actions"]) for e in eps}) >= 3
    assert 0.2 < np.mean(np.concatenate([e["keep"][1:].ravel() for e in eps])) < 0.9
    got, row, started = [[] for _ in eps], [None] * 3, 0
    for t, live, logits in calls:  # a row at t = 0 has taken the next episode, in row order
        for r in np.flatnonzero(live):
            if t[r] == 0:
                row[r], started = started, started + 1
            got[row[r]].append(logits[r])
    for e, g in zip(eps, got):
        plain = pol.conversation(e["feats"], e["keep"], e["actions"], e["cat"])
        torch.testing.assert_close(torch.stack(g), plain, rtol=0, atol=1e-5)


@pytest.mark.parametrize("delta", [0.995, 1.0])
def test_cached_rollout_logprobs_equal_the_one_pass_forward(delta):
    pol = _walker()
    eps = [L.rollout(pol, [1_000_500 + i], [i], n, delta, record=True)[0]
           for i, n in enumerate([9, 31, 40])]
    batch = L.rollout(
        pol, [1_000_500 + i for i in range(6)], range(6), 40, delta, rows=3, record=True
    )
    for group in (eps, batch):
        assert len({len(e["actions"]) for e in group}) >= 2                   # ragged
        rec = torch.as_tensor(np.concatenate([e["logp"] for e in group])).float()
        assert (_onepass_logp(pol, group) - rec).abs().max() < 1e-5
    kept = np.concatenate([e["keep"][1:].ravel() for e in eps])
    assert (kept.all() if delta == 1.0 else kept.mean() < 0.9)


def test_the_padded_pass_for_gpus_gives_the_per_episode_logits():
    """On CUDA a minibatch is one padded, masked pass; on a CPU one causal pass per episode. Both
    must read the same logits at every action token of a ragged batch."""
    pol = _walker(4)
    eps = L.rollout(
        pol, [1_000_520 + i for i in range(5)], range(5), 35, L.Config().delta, rows=5, record=True
    )
    assert len({len(e["actions"]) for e in eps}) >= 3
    with torch.no_grad():
        (a, ia, sa), (b, ib, sb) = pol(eps, padded=False), pol(eps, padded=True)
    assert torch.equal(ia, ib)
    assert (a[ia] - b[ib]).abs().max() < 1e-5 and (sa[ia] - sb[ib]).abs().max() < 1e-5


needs_cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")


@needs_cuda
def test_on_cuda_the_default_padded_pass_gives_the_cpu_per_episode_logits():
    """What a GPU run trains on: the default forward on CUDA (one padded pass) reads the logits the
    CPU's per-episode passes read, on a ragged batch of recorded episodes at the default delta."""
    pol = _walker(4)
    eps = L.rollout(pol, [1_000_520 + i for i in range(5)], range(5), 35, 0.995, rows=5,
                    record=True)
    assert len({len(e["actions"]) for e in eps}) >= 3
    with torch.no_grad():
        a, ia, sa = pol(eps, padded=False)
        b, ib, sb = copy.deepcopy(pol).cuda()(eps)
    ib = ib.cpu()
    assert torch.equal(ia, ib)
    assert (a[ia] - b.cpu()[ib]).abs().max() < 1e-4
    assert (sa[ia] - sb.cpu()[ib]).abs().max() < 1e-4


@needs_cuda
def test_a_cuda_rollout_records_the_log_probs_of_its_own_forward_pass():
    pol = _walker().cuda()
    eps = L.rollout(pol, [1_000_500 + i for i in range(6)], range(6), 40, 0.995, rows=3,
                    record=True)
    assert len({len(e["actions"]) for e in eps}) >= 2
    rec = torch.as_tensor(np.concatenate([e["logp"] for e in eps])).float()
    assert (_onepass_logp(pol, eps) - rec).abs().max() < 1e-4


def test_recorded_features_are_the_encoders_features_of_the_replayed_frames():
    """PPO reuses what the rollout computed: replaying the recorded actions in a fresh environment
    renders the same frames, and the frozen encoder gives them the recorded features (to float
    rounding: the rollout encodes a batch of its rows, here all frames at once)."""
    pol = _walker(3)
    eps = L.rollout(
        pol, [1_000_510, 1_000_511, 1_000_512], [1, 2, 3], 30, L.Config().delta, rows=2, record=True
    )
    for ep in eps:
        env = L.NavEnv(30)
        frames = [env.reset(ep["seed"])[0]["rgb"]]
        for a in ep["actions"][:-1]:
            frames.append(env.step(int(a))[0]["rgb"])
        np.testing.assert_allclose(
            ep["feats"], pol.encode(np.stack(frames)).numpy(), rtol=0, atol=1e-5
        )


def test_rope_scores_depend_only_on_how_many_steps_apart():
    torch.manual_seed(0)
    # (B, S, heads, head_dim)
    q, k = torch.randn(2, 1, 5, 2, 16).unbind(0)
    pos_q, pos_k = torch.tensor([[0, 3, 3, 7, 40]]), torch.tensor([[1, 1, 9, 2, 300]])

    def scores(pq, pk):
        return torch.einsum("bshd,bshd->bsh", L.rope(q, pq), L.rope(k, pk))
    plain = torch.einsum("bshd,bshd->bsh", q, k)
    # t = 0: no rotation
    assert torch.allclose(L.rope(q, torch.zeros_like(pos_q)), q)
    # same step: as without
    assert torch.allclose(scores(pos_q, pos_q), plain, atol=1e-5)
    assert torch.allclose(scores(pos_q + 57, pos_k + 57), scores(pos_q, pos_k), atol=1e-4)
    assert not torch.allclose(scores(pos_q, pos_k), scores(pos_q, pos_k + 1), atol=1e-2)


# ------------------------------------------------------------ online token pruning (Eq. 6)
@pytest.fixture(scope="module")
def demos():
    """40 demonstrations in training houses, for the tests that only read them."""
    return [L.demonstrate(s) for s in range(1_000_300, 1_000_340)]


def _features(frames, seed=0):
    torch.manual_seed(seed)
    return L.Policy().encode(frames).numpy()


def _reference_masks(feats, delta):
    """Eq. (6) written out: keep a token iff its max cosine to the kept tokens before is < delta."""
    feats = feats / np.linalg.norm(feats, axis=-1, keepdims=True)
    hist, masks = np.zeros((0, feats.shape[-1])), []
    for t, f in enumerate(feats):
        keep = np.ones(len(f), bool) if (t == 0 or delta >= 1) else (f @ hist.T).max(1) < delta
        hist = np.concatenate([hist, f[keep]])
        masks.append(keep)
    return np.array(masks)


def test_pruning_rule_first_frame_and_delta_one():
    frames = _features(L.demonstrate(1_000_600)["frames"])
    # batched together
    ragged = [
        frames,
        _features(L.demonstrate(1_000_603)["frames"]),
        frames[:7],
        frames[::-1][:30].copy(),
    ]
    for delta in (0.9, L.Config().delta):
        masks = L.prune_masks(ragged, delta, rows=3)
        assert masks[0][0].all() and not masks[0].all()
        for f, m in zip(ragged, masks):
            assert np.array_equal(m, _reference_masks(f, delta))
    assert all(m.all() for m in L.prune_masks(ragged, 1.0))
    assert L.prune_masks([np.repeat(frames[:1], 5, 0)], 1.0)[0].all()      # even identical frames


def test_a_future_frame_never_changes_an_earlier_mask(demos):
    frames = max((d["frames"] for d in demos), key=len)
    delta, k = L.Config().delta, len(frames) // 2
    full = L.prune_masks([_features(frames)], delta)[0]
    assert not full.all()
    assert np.array_equal(L.prune_masks([_features(frames[:k])], delta)[0], full[:k])
    changed = frames.copy()
    changed[k:] = 255 - changed[k:]
    assert np.array_equal(L.prune_masks([_features(changed)], delta)[0][:k], full[:k])


def test_pruned_tokens_have_no_influence_on_any_output():
    pol = _walker(1, stop=-8.0)
    ep = L.rollout(pol, [1_000_602], [0], 40, L.Config().delta, record=True)[0]
    assert not ep["keep"].all()
    scribbled = dict(ep, feats=ep["feats"].copy())
    rng = np.random.default_rng(0)
    for t, p in zip(*np.nonzero(~ep["keep"])):
        scribbled["feats"][t, p] = rng.normal(0, 3, L.FEAT)
    np.testing.assert_allclose(_onepass_logp(pol, [scribbled]), _onepass_logp(pol, [ep]), atol=1e-6)
    t, p = map(int, np.argwhere(ep["keep"][1:])[0])
    # a kept token does count
    scribbled["feats"][t + 1, p] *= -1
    assert (_onepass_logp(pol, [scribbled]) - _onepass_logp(pol, [ep])).abs().max() > 1e-4


def test_a_rollouts_recorded_masks_are_eq_6_with_rows_reused():
    """Seven episodes on two rows, each house rolled out again and again (as RL's groups are): a
    row's next episode starts from no pruning history, though it sees the same first frame."""
    eps = L.rollout(_walker(5), [1_000_530] * 4 + [1_000_531] * 3, range(7), 45,
                    L.Config().delta, rows=2, record=True)
    assert len({len(e["actions"]) for e in eps}) >= 3
    for ep in eps:
        assert np.array_equal(ep["keep"], _reference_masks(ep["feats"], L.Config().delta))
    assert not all(ep["keep"].all() for ep in eps)


# ------------------------------------------------------------ sampling (Eq. 8)
class _Tabled(L.Policy):
    """A policy whose pi(. | s_t) is softmax(z), z = W[goal] + U[previous action] + c t: another
    distribution in every row (goals, previous actions) and at every step (t)."""

    def __init__(self):
        super().__init__()
        g = torch.Generator().manual_seed(11)
        self.W = torch.randn(len(L.CATEGORIES), 4, generator=g)
        self.U = torch.randn(len(L.ACTIONS) + 1, 4, generator=g)
        self.c = torch.tensor([0.0, 0.02, -0.02, 0.01])
        self.W[:, L.STOP] -= 2.5                                  # long episodes: few stops

    def logits(self, cat, prev, t):
        t = torch.as_tensor(t, dtype=torch.float32)[..., None]
        return self.W[cat] + self.U[prev] + self.c * t

    def step(self, cache, feats, prev, t, keep, cat, live):
        return self.logits(cat, prev, t)


def test_the_rollout_samples_each_row_from_its_own_pi():
    """Eq. (8): each recorded draw is the inverse CDF, under its own row's and step's pi, at the
    next uniform of the episode's own generator (seeded by its key), and its recorded log-prob is
    log pi(a); pooled over every step of many episodes on 8 rows, the counts of the four actions
    match the sum of the steps' probabilities (chi-square, 3 degrees of freedom)."""
    pol = _Tabled()
    seeds = range(1_000_300, 1_000_340)  # the demos fixture's houses: cached by the tests above
    eps = L.rollout(pol, seeds, range(40), 40, L.Config().delta, rows=8)
    counts, expected = np.zeros(4), np.zeros(4)
    for key, e in enumerate(eps):
        prev = np.r_[L.START, e["actions"][:-1]]
        t = np.arange(len(prev))
        p = torch.log_softmax(pol.logits(e["cat"], torch.as_tensor(prev), t), -1).exp().numpy()
        rng = np.random.default_rng(key)
        for p_t, a, logp in zip(p, e["actions"], e["logp"]):
            u, total, b = rng.random() * p_t.sum(), 0.0, 0
            while b < 3 and total + p_t[b] < u:                # the first action reaching u
                total += p_t[b]
                b += 1
            assert a == b and logp == pytest.approx(np.log(p_t[a]), abs=1e-6)
        counts += np.bincount(e["actions"], minlength=4)
        expected += p.sum(0)
    assert counts.sum() > 500 and len({e["cat"] for e in eps}) >= 4
    chi2 = (((counts - expected) ** 2) / expected).sum()
    assert chi2 < 16.27                                       # p = 0.001 at 3 degrees of freedom


# ============================================================ 3. HAPO (Sec. III-C, IV-B)
# The estimator against Eq. (4)'s plain double loop and its limits; REINFORCE++, GRPO and RLOO
# written here from their definitions (verl's), each as a special case, with why it holds.
def ragged(rng, n, lo=1, hi=40, outcome=False):
    lens = rng.integers(lo, hi, n)
    if outcome:
        return [np.r_[np.zeros(k - 1), rng.normal()] for k in lens]
    return [rng.normal(size=k) for k in lens]


def returns(r, gamma):
    return np.array([sum(gamma ** (k - t) * r[k] for k in range(t, len(r))) for t in range(len(r))])


def whiten(xs, unbiased=True):
    """REINFORCE++ (verl): whiten over every step of the batch, var (N-1), eps 1e-8."""
    flat = np.concatenate(xs)
    var = flat.var(ddof=1 if unbiased else 0)
    return [(x - flat.mean()) / np.sqrt(var + 1e-8) for x in xs]


def test_discounted_returns():
    r = np.array([1.0, -2.0, 0.5, 3.0])
    np.testing.assert_allclose(L.discounted_returns(r, 0.9), returns(r, 0.9))


@pytest.mark.parametrize("n_new", [12, 5])
def test_constant_kernel_with_batch_whitening_is_reinforce_plus_plus(n_new):
    """REINFORCE++ (verl): A = whiten(G) over the batch's steps. Why: with K = 1 every sample
    weighs alike, so Eq. (4)'s V without leave-one-out is one number for every step, the mean
    return over all the buffer's steps (checked); A = G - V shifts every step by it, and the
    whitening, which subtracts the batch's mean and divides by a spread no shift changes, cancels
    any constant. With outcome rewards and gamma = 1 every G_t of a trajectory is its score s_i;
    with one sample per trajectory and leave-one-out V_i = (S - s_i) / (n - 1) is affine in s_i,
    so A is too, and the whitening cancels that as well."""
    rng = np.random.default_rng(n_new)
    R = ragged(rng, 12)
    A, G, V = L.hapo_advantages(R, list(range(12)), n_new, "constant", gamma=0.95, loo=False)
    every = np.concatenate([returns(r, 0.95) for r in R])        # the whole buffer's steps
    for v in V:
        np.testing.assert_allclose(v, every.mean(), atol=1e-12)
    ref = whiten([returns(r, 0.95) for r in R[-n_new:]])
    for a, b in zip(A, ref):
        np.testing.assert_allclose(a, b, atol=1e-10)
    # outcome rewards, outcome features, leave-one-out: the LOO baseline is affine in the score
    R = ragged(rng, 12, outcome=True)
    G = [returns(r, 1.0) for r in R]
    A = whiten([g - v for g, v in zip(G[-n_new:], outcome_baseline(R, "constant", n_new, True))])
    for a, b in zip(A, whiten(G[-n_new:])):
        np.testing.assert_allclose(a, b, atol=1e-10)


def test_leave_one_out_with_dense_rewards_is_not_reinforce_plus_plus():
    rng = np.random.default_rng(3)
    R = ragged(rng, 10)
    A, _, _ = L.hapo_advantages(R, list(range(10)), 10, "constant", gamma=0.95, loo=True)
    ref = whiten([returns(r, 0.95) for r in R])
    assert max(np.abs(a - b).max() for a, b in zip(A, ref)) > 1e-3


def test_the_reinforce_plus_plus_row_runs_reinforce_plus_plus(monkeypatch):
    """--kernel constant --reward sparse trains on REINFORCE++'s advantages exactly (whitened
    returns, no leave-one-out), from the second update on too, when the buffer holds more than the
    new trajectories; HAPO's constant-kernel row (leave-one-out, dense) does not."""
    rng = np.random.default_rng(0)

    def rollout(policy, seeds, keys, *args, **kwargs):  # random trajectories, no simulator
        lens = rng.integers(5, 30, len(seeds))
        return [dict(seed=s, actions=np.ones(n, int), rewards=rng.normal(size=n),
                     success=bool(rng.random() < 0.5), dist=rng.uniform(0, 9, n + 1))
                for s, n in zip(seeds, lens)]
    seen = {}

    def ppo_update(policy, ref, opt, trajs, A, order, gen):
        seen.update(trajs=trajs, A=A)
        return []
    monkeypatch.setattr(L, "rollout", rollout)
    monkeypatch.setattr(L, "ppo_update", ppo_update)
    for reward, exact in (("sparse", True), ("dense", False)):
        cfg = L.parse_args(["--kernel", "constant", "--reward", reward, "--ranks", "1"])
        buffer = deque(maxlen=L.BUFFER)
        for u in (1, 2):
            L.rl_update(None, None, None, cfg, buffer, u, np.random.default_rng(u), None)
            assert len(buffer) == u * L.ROLLOUT_BATCH
            ref = whiten([returns(t["rewards"], cfg.gamma) for t in seen["trajs"]])
            gap = max(np.abs(a - b).max() for a, b in zip(seen["A"], ref))
            assert gap < 1e-10 if exact else gap > 1e-3


def grpo(scores, groups):
    """verl compute_grpo_outcome_advantage: (s - mean_g) / (std_g + 1e-6), unbiased std; a group of
    one has mean 0 and std 1."""
    out = np.zeros(len(scores))
    for g in set(groups):
        idx = [i for i, x in enumerate(groups) if x == g]
        s = np.array([scores[i] for i in idx])
        mean, std = (0.0, 1.0) if len(s) == 1 else (s.mean(), s.std(ddof=1))
        out[idx] = (s - mean) / (std + 1e-6)
    return out


def outcome_baseline(R, kernel, n_new, loo, groups=None):
    """longnav's baseline with one regression sample per trajectory, its return G_0 (gamma 1)."""
    feat, K = L.kernel_features(kernel, None, [len(r) for r in R], groups)
    return L.baseline([returns(r, 1.0) for r in R], feat, K, n_new, loo=loo, outcome=True)


def test_trajectory_kernel_outcome_no_loo_group_norm_is_grpo():
    """GRPO (verl): (s - mean_g) / (std_g + 1e-6) over each group's scores. Why: the trajectory
    kernel weighs 1 within a group and 0 across, so with one outcome sample per trajectory and no
    leave-one-out Eq. (4)'s V is the mean score of the trajectory's group, itself included
    (checked); group_standardise then subtracts the group's mean of A = s - V, which is 0, and
    divides by its spread, which is the scores' own. A trajectory alone in its group is its own
    baseline: A = 0."""
    rng = np.random.default_rng(4)
    groups = [0, 0, 0, 0, 1, 1, 1, 2, 3, 3]
    R = ragged(rng, len(groups), outcome=True)
    R[5] = R[4] * 1.0                                # ties are fine
    V = outcome_baseline(R, "trajectory", len(R), False, groups)
    for v, g in zip(V, groups):
        mean = np.mean([r.sum() for r, h in zip(R, groups) if h == g])
        np.testing.assert_allclose(v, mean, atol=1e-12)
    A = L.group_standardise([returns(r, 1.0) - v for r, v in zip(R, V)], groups)
    ref = grpo([r.sum() for r in R], groups)
    for a, b, r, g in zip(A, ref, R, groups):
        # documented difference: 0, not verl's raw score
        lone = groups.count(g) == 1
        np.testing.assert_allclose(a, np.full(len(r), 0.0 if lone else b), atol=1e-9)
    same = [np.r_[np.zeros(3), 2.0] for _ in range(3)]  # all-equal group: zero advantage
    V = outcome_baseline(same, "trajectory", 3, False, [7, 7, 7])
    A = L.group_standardise([returns(r, 1.0) - v for r, v in zip(same, V)], [7, 7, 7])
    assert all(np.all(a == 0) for a in A)


def test_trajectory_kernel_outcome_loo_no_norm_is_rloo():
    """RLOO (verl): each score minus the mean of the others' in its group. Why: with leave-one-out
    the trajectory kernel's sums run over the group's other members alone, so V is that mean, and
    no normalisation follows; it is n / (n - 1) times the score's distance from the group's mean.
    A trajectory alone in its group has no other sample: V = 0, its score passes through."""
    rng = np.random.default_rng(5)
    groups = [0, 0, 0, 1, 1, 2]
    R = ragged(rng, len(groups), outcome=True)
    s = np.array([r.sum() for r in R])
    V = outcome_baseline(R, "trajectory", len(R), True, groups)
    A = [returns(r, 1.0) - v for r, v in zip(R, V)]
    for i, a in enumerate(A):
        others = [s[j] for j in range(len(s)) if groups[j] == groups[i] and j != i]
        # a group of one passes through (verl)
        expect = s[i] - np.mean(others) if others else s[i]
        np.testing.assert_allclose(a, expect, atol=1e-10)
        if others:
            n = len(others) + 1
            assert expect == pytest.approx(
                n
                / (n - 1)
                * (s[i] - s[[j for j in range(len(s)) if groups[j] == groups[i]]].mean())
            )


def naive_baseline(R, gamma, sigma, feature=lambda i, t: t):
    """Eq. (4) with a Gaussian kernel over a step's feature (default: its time step), as a plain
    loop over (i, t, j, t')."""
    G = [returns(r, gamma) for r in R]
    V = []
    for i, gi in enumerate(G):
        v = []
        for t in range(len(gi)):
            num = den = 0.0
            for j, gj in enumerate(G):
                if j == i:
                    continue
                for tp in range(len(gj)):
                    k = math.exp(-(feature(i, t) - feature(j, tp)) ** 2 / (2 * sigma ** 2))
                    num, den = num + k * gj[tp], den + k
            v.append(num / den)
        V.append(np.array(v))
    return G, V


def loo_regression(G, F, kernel, new=None):
    """Eq. (4) over a buffer, each step's V the kernel-weighted mean of the other trajectories'
    returns: sum_{j != i} sum_t' k(F_i[t], F_j[t']) G_j[t'] / sum_{j != i} sum_t' k(...), for the
    trajectories i in new (default all); F: each step's feature, k(a, b) of two arrays of them.
    The loop over i written out, its double sum over (j, t') as one weighted sum over the others'
    steps (the loop naive_baseline writes, checked equal below; quick enough for whole buffers).
    Where no other step weighs (a lone group, or every weight underflows) V = 0: verl's RLOO."""
    V = []
    for i in range(len(G)) if new is None else new:
        others = [j for j in range(len(G)) if j != i]
        g = np.concatenate([np.asarray(G[j], float) for j in others])
        w = kernel(np.asarray(F[i])[:, None], np.concatenate([F[j] for j in others])[None])
        num, den = w @ g, w.sum(1)
        V.append(np.where(den > 0, num / np.where(den > 0, den, 1.0), 0.0))
    return V


def gaussian(sigma):
    """Eq. (9)'s k(f, f') = exp(-|f - f'|^2 / (2 sigma^2)); sigma = inf weighs all alike."""
    return lambda a, b: np.exp(-((a - b) ** 2) / (2 * sigma ** 2))


def same(a, b):
    """The trajectory kernel: 1 within a group (here: a house's rollouts), 0 across."""
    return (a == b).astype(float)


def every(a, b):
    """The constant kernel (sigma = inf): every other step weighs 1."""
    return np.ones(np.broadcast_shapes(np.shape(a), np.shape(b)))


def steps_to_walk(d):
    """The distance kernel's feature: the geodesic distance before each step in 0.25 m steps."""
    return np.array([round(x / 0.25) for x in d[:-1]])


def test_vectorised_estimator_equals_the_naive_loop_and_excludes_itself():
    rng = np.random.default_rng(6)
    R = ragged(rng, 7, hi=25)
    G_ref, V_ref = naive_baseline(R, 0.9, 4.0)
    A, G, V = L.hapo_advantages(R, list(range(7)), 7, "timestep", sigma=4.0, gamma=0.9, loo=True)
    A_ref = whiten([gr - vr for gr, vr in zip(G_ref, V_ref)])
    for a, g, v, gr, vr, ar in zip(A, G, V, G_ref, V_ref, A_ref):
        np.testing.assert_allclose(v, vr, atol=1e-10)
        np.testing.assert_allclose(g, gr, atol=1e-10)
        np.testing.assert_allclose(a, ar, atol=1e-10)
    # the buffer-sized reference the tests below use regresses as the plain loop does
    for v, vr in zip(loo_regression(G_ref, [np.arange(len(g)) for g in G_ref], gaussian(4.0)),
                     V_ref):
        np.testing.assert_allclose(v, vr, atol=1e-12)
    R2 = [r.copy() for r in R]
    R2[3] = R2[3] * 10 + 5                           # trajectory 3's own returns change ...
    _, _, V2 = L.hapo_advantages(R2, list(range(7)), 7, "timestep", sigma=4.0, gamma=0.9)
    np.testing.assert_allclose(V2[3], V[3], atol=1e-10)    # ... its baseline does not
    assert np.abs(V2[0] - V[0]).max() > 1e-6               # the others' do


def test_a_step_far_from_every_other_sample_keeps_its_kernel_regression():
    """One 350-step rollout among short ones (sigma = 30): its late steps' baselines are tiny
    weighted sums, still Eq. (4), not 0; leaving itself out loses no precision there."""
    rng = np.random.default_rng(8)
    R = ragged(rng, 5, lo=20, hi=40) + [rng.normal(size=350)]
    G_ref, V_ref = naive_baseline(R, 0.95, 30.0)
    _, _, V = L.hapo_advantages(R, list(range(6)), 1, "timestep", sigma=30.0)
    np.testing.assert_allclose(V[0], V_ref[-1], rtol=1e-9, atol=1e-12)
    assert np.all(V[0][300:] != 0)


def test_distance_kernel_regresses_on_the_steps_still_to_walk():
    rng = np.random.default_rng(16)
    R = ragged(rng, 6, hi=20)
    # geodesic distance before each step, and at the end
    D = [rng.uniform(0, 12, len(r) + 1) for r in R]
    G_ref, V_ref = naive_baseline(R, 0.9, 5.0, lambda i, t: round(D[i][t] / 0.25))
    A, G, V = L.hapo_advantages(R, list(range(6)), 6, "distance", sigma=5.0, gamma=0.9, dists=D)
    A_ref = whiten([gr - vr for gr, vr in zip(G_ref, V_ref)])
    for a, v, vr, ar in zip(A, V, V_ref, A_ref):
        np.testing.assert_allclose(v, vr, atol=1e-10)
        np.testing.assert_allclose(a, ar, atol=1e-10)
    with pytest.raises(ValueError, match="dists"):
        L.hapo_advantages(R, list(range(6)), 6, "distance")


def test_timestep_kernel_limits():
    rng = np.random.default_rng(7)
    R = ragged(rng, 8, lo=5, hi=30)
    wide = L.hapo_advantages(R, list(range(8)), 8, "timestep", sigma=1e7, gamma=0.95)[2]
    const = L.hapo_advantages(R, list(range(8)), 8, "constant", gamma=0.95)[2]
    for a, b in zip(wide, const):
        np.testing.assert_allclose(a, b, atol=1e-6)
    narrow = L.hapo_advantages(R, list(range(8)), 8, "timestep", sigma=1e-2, gamma=0.95)[2]
    G = [returns(r, 0.95) for r in R]
    for i, v in enumerate(narrow):
        for t in range(len(v)):
            others = [g[t] for j, g in enumerate(G) if j != i and len(g) > t]
            if others:
                assert v[t] == pytest.approx(np.mean(others), abs=1e-9)


def test_degenerate_buffers_give_finite_documented_values():
    one = [np.array([1.0, 2.0, -1.0])]
    A, G, V = L.hapo_advantages(one, [0], 1, "timestep")
    np.testing.assert_allclose(V[0], 0.0)                      # nobody to leave out to: no baseline
    np.testing.assert_allclose(G[0], returns(one[0], 0.95))
    assert np.all(np.isfinite(A[0]))
    same = [np.r_[np.zeros(k - 1), 1.0] for k in (2, 4, 7, 4, 9)]   # gamma = 1: every G_t is 1
    A, _, _ = L.hapo_advantages(same, list(range(5)), 5, "timestep", gamma=1.0)
    assert all(np.allclose(a, 0, atol=1e-6) for a in A)          # equal returns: zero advantage
    short = [np.array([x]) for x in (1.0, -1.0, 3.0)]
    A, _, V = L.hapo_advantages(short, [0, 1, 2], 3, "timestep")
    np.testing.assert_allclose([v[0] for v in V], [1.0, 2.0, 0.0])
    assert all(np.all(np.isfinite(a)) for a in A)
    # steps only one trajectory reached
    lone = [np.ones(3), np.ones(300)]
    A, _, V = L.hapo_advantages(lone, [0, 1], 2, "timestep", sigma=1.0)
    assert np.all(np.isfinite(V[1])) and np.all(np.isfinite(A[1])) and V[1][-1] == 0.0


def test_r_squared_is_the_share_of_the_returns_variance_a_curve_of_t_explains():
    """Returns that are a known curve of t plus noise (gamma = 0: G = r): the timestep baseline
    recovers the curve, so R^2 is the curve's share of Var(G); the constant one predicts nothing."""
    rng = np.random.default_rng(3)
    steps = [np.arange(n) for n in rng.integers(60, 120, 300)]
    G = [2 * np.sin(t / 12) + rng.normal(0, 0.7, len(t)) for t in steps]
    curve = np.concatenate([2 * np.sin(t / 12) for t in steps])
    share = curve.var() / (curve.var() + 0.7 ** 2)
    V = L.hapo_advantages(G, list(range(300)), 300, "timestep", sigma=3.0, gamma=0.0)[2]
    assert L.r_squared(G, V) == pytest.approx(share, abs=0.01)
    flat = L.hapo_advantages(G, list(range(300)), 300, "constant", gamma=0.0)[2]
    assert L.r_squared(G, flat) == pytest.approx(0.0, abs=1e-3)


def test_sigma_auto_picks_the_sigma_a_plain_grid_search_picks():
    """--sigma auto: of the grid 1, 3, 10, 30, 100, 300, inf, the sigma whose leave-one-out baseline
    has the least squared error over the buffer's steps, its returns discounted at the run's gamma
    (Eq. 3) and its steps compared by the run's kernel. Returns with a trend in t under noise: at
    gamma 0 (G = r) against naive_baseline's loop; at gamma 0.95 against the loop of
    loo_regression, by the timestep kernel and by the distance kernel (distances falling 0.2 m a
    step). No choice is the narrowest or the widest, and each would differ had the search ignored
    the discount (gamma 0's choice) or the distances (the timestep kernel's): checked."""
    grid = (1.0, 3.0, 10.0, 30.0, 100.0, 300.0, math.inf)
    assert L.SIGMA_GRID == grid
    rng = np.random.default_rng(11)
    R = [np.sin(np.arange(n) / 4) + rng.normal(0, 1.0, n) for n in rng.integers(10, 30, 12)]

    def error(sigma):
        G, V = naive_baseline(R, 0.0, sigma)
        return np.mean(np.concatenate([(g - v) ** 2 for g, v in zip(G, V)]))
    expect = min(grid, key=error)
    assert expect not in (grid[0], grid[-1])
    assert L.auto_sigma(R, list(range(12)), "timestep", 0.0) == expect
    # gamma 0.95; the trend slower, the noise larger, so that the discount moves the choice
    rng = np.random.default_rng(0)
    lens = rng.integers(20, 60, 10)
    R = [np.sin(np.arange(n) / 8) + rng.normal(0, 2.0, n) for n in lens]
    D = [np.abs(rng.uniform(3, 12) - 0.2 * np.arange(n + 1) + rng.normal(0, 0.4, n + 1))
         for n in lens]
    features = {"timestep": [np.arange(n) for n in lens], "distance": [steps_to_walk(d) for d in D]}

    def plain_pick(kernel, gamma):  # the first of equals, as min takes it
        G = [returns(r, gamma) for r in R]

        def error(sigma):
            V = loo_regression(G, features[kernel], gaussian(sigma))
            return np.mean(np.concatenate([(g - v) ** 2 for g, v in zip(G, V)]))
        return min(grid, key=error)
    pick = {(k, g): plain_pick(k, g) for k in features for g in (0.0, 0.95)}
    for k in features:
        assert pick[k, 0.95] not in (grid[0], grid[-1]) and pick[k, 0.95] != pick[k, 0.0], pick
    assert pick["distance", 0.95] != pick["timestep", 0.95], pick
    assert L.auto_sigma(R, list(range(10)), "timestep", 0.95) == pick["timestep", 0.95]
    assert L.auto_sigma(R, list(range(10)), "distance", 0.95, D) == pick["distance", 0.95]


# ============================================================ 4. training (Sec. IV-C)
# Imitation (Eq. 10) and its length-balanced sampler; the PPO objective (Eq. 11) against autograd
# of its plain form, its clips, KL and ClipCov; then tiny runs of the two stages.

# ------------------------------------------------------------ imitation (Eq. 10)
def test_il_loss_counts_only_action_positions():
    pol = _walker(2)
    eps = L.rollout(pol, [1_000_700, 1_000_701], [0, 1], 20, L.Config().delta, record=True)
    logits, is_act, _ = pol(eps)
    targets = torch.zeros(is_act.shape, dtype=torch.long)
    targets[is_act] = torch.as_tensor(np.concatenate([e["actions"] for e in eps]))
    base = L.il_loss(logits, targets, is_act)
    other = targets.clone()
    other[~is_act] = torch.randint(0, 4, (int((~is_act).sum()),))
    assert L.il_loss(logits, other, is_act).item() == base.item()
    other[is_act] = (other[is_act] + 1) % 4
    assert L.il_loss(logits, other, is_act).item() != pytest.approx(base.item())
    ref = -torch.log_softmax(logits[is_act], -1).gather(1, targets[is_act][:, None]).mean()
    assert base.item() == pytest.approx(ref.item(), rel=1e-6)


def test_instruction_check_measures_p_stop_under_right_and_wrong_goals():
    """With the blocks silenced (zero output projections), the action token's logits are
    head(LN(D(a_{t-1}) + goal + slot)) by hand: a goal-dependent STOP bias is what the check reads.
    """
    torch.manual_seed(0)
    pol = L.Policy()
    with torch.no_grad():
        for blk in pol.blocks:
            for lin in (blk.proj, blk.mlp[2]):
                lin.weight.zero_(), lin.bias.zero_()
        pol.instr.weight.copy_(torch.randn(len(L.CATEGORIES), 64) * 3)
    cfg = L.Config(delta=1.0)
    got = L.instruction_check(pol, cfg, n=4)
    demos = [L.demonstrate(L.CHECK_SEEDS + i) for i in range(4)]
    p = []
    with torch.no_grad():
        for shift in range(6):
            ps = []
            for d in demos:
                t = np.flatnonzero(d["actions"] == L.STOP)
                prev = np.where(t > 0, d["actions"][t - 1], L.START)
                x = (
                    pol.act.weight[prev]
                    + pol.instr.weight[(d["cat"] + shift) % 6]
                    + pol.slot.weight[pol.slot_act]
                )
                ps += torch.softmax(pol.head(pol.ln(x))[:, :4], -1)[:, L.STOP].tolist()
            p.append(np.mean(ps))
    assert got["right"] == pytest.approx(p[0], rel=1e-4) and got["wrong"] == pytest.approx(
        np.mean(p[1:]), rel=1e-4
    )
    assert abs(got["right"] - got["wrong"]) > 1e-3  # the goal does change it here


def test_length_balanced_sampler_flattens_the_length_histogram():
    """The appendix's uniform sampling over lengths 0-400: every 50-step bin below 400 as often,
    a longer demonstration never; random sampling follows the data."""
    rng = np.random.default_rng(0)
    lengths = np.r_[
        rng.integers(1, 50, 800), rng.integers(50, 150, 150), rng.integers(150, 400, 50),
        rng.integers(400, 501, 30),
    ]
    bins = lengths // 50
    share = lambda idx: np.bincount(bins[idx], minlength=bins.max() + 1) / len(idx)
    uniform = share(L.LengthSampler(lengths, "uniform", np.random.default_rng(1))(20_000))
    raw = share(L.LengthSampler(lengths, "random", np.random.default_rng(1))(20_000))
    assert np.all(uniform[8:] == 0)                                  # 400 steps or more: never
    target = 1 / 8
    assert np.abs(uniform[:8] - target).max() < 0.2 * target
    assert raw[0] > 0.7 and raw[8:].sum() > 0.02 and np.abs(raw - target).max() > 3 * target


def test_uniform_sampling_with_no_short_demonstration_is_one_clear_line():
    with pytest.raises(SystemExit, match="no demonstration is shorter than 400 steps"):
        L.LengthSampler([450, 500], "uniform", np.random.default_rng(0))
    assert len(L.LengthSampler([450, 500], "random", np.random.default_rng(0))(3)) == 3


# ------------------------------------------------------------ the objective (Eq. 11)
def _ppo_inputs(seed, n=64, trajs=4):
    g = torch.Generator().manual_seed(seed)
    logits = torch.randn(n, 4, generator=g, requires_grad=True)
    actions = torch.randint(0, 4, (n,), generator=g)
    adv = torch.randn(n, generator=g)
    lens = np.array_split(np.arange(n), trajs)
    weight = torch.cat([torch.full((len(x),), 1 / (trajs * len(x))) for x in lens])
    return logits, actions, adv, weight


def _ppo_loss(logits, actions, old, adv, ref, weight, gen=None, cov_ratio=L.COV_RATIO):
    """The objective of one process: ppo_terms, ClipCov over the same steps, the weighted sum."""
    pg, kl, steps = L.ppo_terms(logits, actions, old, adv, ref)
    frozen = L.clipcov(steps, gen, cov_ratio)
    return L.ppo_loss(pg, kl, weight, frozen), L.ppo_stats(steps, frozen)


def test_at_theta_old_the_gradient_is_the_plain_policy_gradient():
    logits, actions, adv, weight = _ppo_inputs(0)
    logp_all = torch.log_softmax(logits, -1)
    old = logp_all.gather(1, actions[:, None])[:, 0].detach()
    loss, _ = _ppo_loss(logits, actions, old, adv, logp_all.detach(), weight, cov_ratio=0)
    (g,) = torch.autograd.grad(loss, logits)
    # Eq. (11)
    pg = -(weight * adv * torch.log_softmax(logits, -1).gather(1, actions[:, None])[:, 0]).sum()
    (g_ref,) = torch.autograd.grad(pg, logits)
    torch.testing.assert_close(g, g_ref, atol=1e-7, rtol=1e-5)


def _single(ratio, a, cov_ratio=0):
    logit = torch.zeros(1, 4, requires_grad=True)
    logp = torch.log_softmax(logit, -1)[0, 1].detach()
    old = logp - math.log(ratio)
    loss, s = _ppo_loss(
        logit,
        torch.tensor([1]),
        old[None],
        torch.tensor([a]),
        torch.log_softmax(logit, -1).detach(),
        torch.ones(1),
        cov_ratio=cov_ratio,
    )
    (g,) = torch.autograd.grad(loss, logit)
    return loss.item(), g.abs().sum().item(), s


def test_clip_bounds_are_asymmetric():
    assert _single(1.25, 1.0)[1] > 0 and _single(1.30, 1.0)[1] == 0          # upper bound 1 + 0.28
    assert _single(1.30, 1.0)[0] == pytest.approx(-1.28, abs=1e-6)
    assert _single(0.85, -1.0)[1] > 0 and _single(0.75, -1.0)[1] == 0          # lower bound 1 - 0.2
    assert _single(0.75, -1.0)[0] == pytest.approx(0.8, abs=1e-6)


def test_dual_clip_caps_the_loss_of_negative_advantages():
    loss, grad, _ = _single(10.0, -0.5)
    assert loss == pytest.approx(3 * 0.5, abs=1e-6) and grad == 0              # not 10 * 0.5
    # below the cap: unclipped
    assert _single(2.0, -0.5)[0] == pytest.approx(2.0 * 0.5, abs=1e-6)
    # positive A: ordinary clip
    assert _single(10.0, 0.5)[0] == pytest.approx(-1.28 * 0.5, abs=1e-6)


def _one_step_grad(ratio, a):
    """The gradient of -A rho at one step (the unclipped surrogate), by autograd: the reference."""
    logit = torch.zeros(1, 4, requires_grad=True)
    logp = torch.log_softmax(logit, -1)[0, 1]
    old = logp.detach() - math.log(ratio)
    (g,) = torch.autograd.grad(-a * torch.exp(logp - old), logit)
    return g.abs().sum().item()


def test_the_dual_clip_and_clipcov_together():
    """Where the clips meet. The lower clip binds only A < 0, so A > 0 with rho < 0.8 keeps the full
    gradient of -A rho; the upper clip binds only A > 0, so for A < 0 and 1.28 < rho < 3 the loss is
    -A rho with its gradient, and past rho = 3 the dual clip makes it the constant -3 A. ClipCov's
    candidates are the steps the PPO clip did not clip (as verl decides), which a dual-capped
    step is not: it can be chosen, and choosing it changes no gradient (it has none), so the two
    never act on the same step's gradient."""
    for ratio, a in ((0.6, 1.0), (0.75, 2.0), (1.5, -1.0), (2.9, -0.5)):
        loss, grad, _ = _single(ratio, a)
        assert loss == pytest.approx(-a * ratio, abs=1e-6)
        assert grad == pytest.approx(_one_step_grad(ratio, a), rel=1e-5) and grad > 0
    # three steps: 0 dual-capped (A < 0, rho 5), 1 clipped by the upper bound (A > 0, rho 1.5),
    # 2 unclipped (rho 1); 0 and 1 have covariance 1.9 (in ClipCov's (1, 5)), 2 near 0, so step 0
    # is the one candidate
    logits = torch.log(torch.tensor([[0.1, 0.3, 0.3, 0.3], [0.7, 0.1, 0.1, 0.1],
                                     [0.25, 0.25, 0.25, 0.25]]))
    logits.requires_grad_(True)
    actions = torch.tensor([0, 0, 0])
    logp = torch.log_softmax(logits, -1).gather(1, actions[:, None])[:, 0].detach()
    old = logp - torch.log(torch.tensor([5.0, 1.5, 1.0]))
    adv = torch.tensor([-2.0, 2.0, 0.1])
    ref = torch.log_softmax(logits, -1).detach()
    pg, kl, steps = L.ppo_terms(logits, actions, old, adv, ref)
    assert steps.clipped.tolist() == [0.0, 1.0, 0.0]                # step 0 is not PPO-clipped
    frozen = L.clipcov(steps, torch.Generator().manual_seed(0), ratio=0.5)
    assert frozen.tolist() == [True, False, False]                # ... so ClipCov may choose it
    assert pg[0].item() == pytest.approx(6.0)                     # -3 A: the dual cap ...
    (g0,) = torch.autograd.grad(pg[0], logits, retain_graph=True)
    assert torch.count_nonzero(g0) == 0                            # ... whose gradient is none
    weight = torch.full((3,), 1 / 3)

    def grad(mask):
        loss = L.ppo_loss(pg, kl, weight, torch.tensor(mask))
        return torch.autograd.grad(loss, logits, retain_graph=True)[0]
    none = grad([False, False, False])
    torch.testing.assert_close(grad([True, False, False]), none, rtol=0, atol=0)  # no change
    assert not torch.allclose(grad([False, False, True]), none)   # freezing step 2 would change


def test_the_ppo_update_steps_along_the_clipped_gradient_of_the_plain_objective(monkeypatch):
    """ppo_update as it runs, two minibatches in a row, a real SGD step after each: every step
    is taken along autograd's gradient of Eq. (11) written here per step from the definitions,
    at the weights of that moment, clipped to norm 1. Per step min(rho A, clip(rho, 1 - 0.2,
    1 + 0.28) A), for A < 0 at least 3 A (the dual clip), minus 0.001 KL(pi || pi_ref) over the
    four actions, weighted 1 / (B |tau_i|) within each minibatch of B = 4; ragged trajectories,
    ratios over [0.1, 10], advantages of both signs (ClipCov off: its own test checks it)."""
    pol, ref = _walker(6), _walker(7)
    trajs = L.rollout(pol, [1_000_550 + i for i in range(8)], range(8), 30, L.Config().delta,
                      rows=8, record=True)
    assert len({len(t["actions"]) for t in trajs}) >= 3
    rng = np.random.default_rng(0)
    for t in trajs:  # pi_old: the recorded policy's log-probs shifted so rho spans [0.1, 10]
        t["logp"] = t["logp"] - rng.uniform(np.log(0.1), np.log(10), len(t["logp"]))
    A = [rng.normal(0, 6.0, len(t["actions"])) for t in trajs]  # large: the clipping binds
    seen = []  # per step: the weights it started from and the gradient it was handed

    class Recording(torch.optim.SGD):
        def step(self):
            seen.append(([p.detach().clone() for p in pol.trainable()],
                         [p.grad.clone() for p in pol.trainable()]))
            super().step()
    monkeypatch.setattr(L, "clipcov", lambda terms, gen=None: torch.zeros_like(terms.clipped) > 0)
    order = np.array([3, 0, 7, 5, 1, 6, 2, 4])
    L.ppo_update(pol, ref, Recording(pol.trainable(), lr=0.2), trajs, A, order, None)
    assert len(seen) == 2
    rho_all, norms = [], []
    for mb, (weights, got) in zip((order[:4], order[4:]), seen):
        now = copy.deepcopy(pol)                          # the policy at that moment's weights
        with torch.no_grad():
            for p, w in zip(now.trainable(), weights):
                p.copy_(w)
        J = 0.0
        for i in mb:
            t = trajs[i]
            logits, is_act, _ = now([t])
            logp = torch.log_softmax(logits[is_act], -1)
            with torch.no_grad():
                logp_ref = torch.log_softmax(ref([t])[0][is_act], -1)
            a = torch.as_tensor(t["actions"])
            adv = torch.as_tensor(A[i], dtype=torch.float32)
            rho = torch.exp(logp.gather(1, a[:, None])[:, 0] - torch.as_tensor(t["logp"]).float())
            rho_all.append(rho.detach())
            obj = torch.minimum(rho * adv, torch.clamp(rho, 0.8, 1.28) * adv)
            obj = torch.where(adv < 0, torch.maximum(obj, 3.0 * adv), obj)
            kl = (logp.exp() * (logp - logp_ref)).sum(-1)
            J = J + (obj - 1e-3 * kl).sum() / (len(mb) * len(a))
        expect = torch.autograd.grad(-J, now.trainable())
        norm = torch.sqrt(sum((g ** 2).sum() for g in expect))
        norms.append(norm.item())
        for g, e in zip(got, expect):                    # clipped: at most norm 1
            torch.testing.assert_close(g, e * min(1.0, 1.0 / (norm.item() + 1e-6)),
                                       rtol=1e-4, atol=1e-7)
    assert min(norms) > 1.2                              # the clipping binds at both steps
    moved = [(a - b).abs().max() for a, b in zip(seen[0][0], seen[1][0])]
    assert max(moved) > 1e-2                             # the first step moved the weights
    rho = torch.cat(rho_all)
    assert rho.min() < 0.2 and rho.max() > 5 and (rho > 3).any()   # both clips and the dual clip


def test_kl_is_the_full_kl_over_the_four_actions():
    logits, actions, adv, weight = _ppo_inputs(1)
    ref = torch.log_softmax(torch.randn(64, 4, generator=torch.Generator().manual_seed(5)), -1)
    p, q = torch.softmax(logits, -1).detach().numpy(), ref.exp().numpy()
    kl = (p * np.log(p / q)).sum(1)
    old = torch.log_softmax(logits, -1).gather(1, actions[:, None])[:, 0].detach()
    loss, s = _ppo_loss(logits, actions, old, adv, ref, weight, cov_ratio=0)
    assert s["kl"] == pytest.approx(kl.mean(), rel=1e-5)
    no_kl, _ = _ppo_loss(
        logits, actions, old, adv, torch.log_softmax(logits, -1).detach(), weight, cov_ratio=0
    )
    assert (loss - no_kl).item() == pytest.approx(L.KL_BETA * (weight.numpy() * kl).sum(), rel=1e-4)


def test_clipcov_detaches_a_few_unclipped_high_covariance_steps():
    n = 10_000
    g = torch.Generator().manual_seed(2)
    logits = torch.randn(n, 4, generator=g, requires_grad=True)
    actions = torch.randint(0, 4, (n,), generator=g)
    logp = torch.log_softmax(logits, -1).gather(1, actions[:, None])[:, 0].detach()
    adv = torch.randn(n, generator=g) * 3
    # 30 % of steps are clipped
    old = logp - torch.where(torch.rand(n, generator=g) < 0.3, 0.5, 0.0)
    weight = torch.full((n,), 1 / n)
    loss, s = _ppo_loss(
        logits, actions, old, adv,
        torch.log_softmax(logits, -1).detach(),
        weight,
        torch.Generator().manual_seed(0),
    )
    per_step = torch.autograd.grad(loss, logits)[0].abs().sum(1)
    cov = (adv - adv.mean()) * (logp - logp.mean())
    ratio = torch.exp(logp - old)
    clipped = -adv * torch.clamp(ratio, 0.8, 1.28) > -adv * ratio
    zero = per_step < 1e-7                          # only the KL round-off remains there
    k = max(1, int(2e-4 * n))
    assert s["cov_frac"] * n == pytest.approx(k)
    dead = zero & ~clipped                        # zero gradient but not explained by the PPO clip
    assert int(dead.sum()) == k
    assert torch.all((cov[dead] > 1) & (cov[dead] < 5))


# ------------------------------------------------------------ the two stages, tiny
# (the fixtures' run folder is shared: a test that would change what is there copies it first)
TINY = [
    "--demos", "6", "--sft-steps", "25", "--batch", "3", "--eval-episodes", "4", "--seed", "3",
    "--views", "300", "--pretrain-steps", "30", "--device", "cpu", "--ranks", "1",
]  # on the CPU wherever the suite runs: only the CUDA checks choose CUDA


@pytest.fixture(scope="module")
def sft_run(tmp_path_factory):
    """The tiny SFT run every later test starts from. Its folder is shared: at the end, its sft.pt
    is the one the run wrote and its evaluation record still that of the run's seed 3 over the 4
    episodes (rl_run, which trains here, adds its seed 0's), or a test changed them."""
    out = str(tmp_path_factory.mktemp("run"))
    summary = L.main(["--stage", "sft", "--out", out] + TINY)

    def written():  # a file written anew, even alike, is another inode (save_atomic renames)
        st = os.stat(os.path.join(out, "sft.pt"))
        return st.st_ino, st.st_mtime_ns
    before = written()
    yield out, summary
    assert written() == before, "a test rewrote the shared sft.pt"
    with open(os.path.join(out, "sft.eval.json")) as f:
        rec = json.load(f)
    assert rec["episodes"] == 4 and 3 in rec["eval_seeds"], "a test rewrote sft.eval.json"
    assert rec["seeds"][rec["eval_seeds"].index(3)] == json.loads(json.dumps(summary["trained"]))


def test_tiny_sft_run_lowers_the_loss_and_writes_a_loadable_checkpoint(sft_run, tmp_path,
                                                                      monkeypatch):
    """What the tiny run was asked for: --sft-steps 25 imitation steps logged, each at the rate the
    linear decay from --lr 2e-3 to 0 gives it (0 once the last is done), the loss falling; one
    checkpoint of the 25 steps whose config is the command line's; the held-out tables of the
    --eval-episodes 4 episodes, before and after; the metrics file's last line, the summary. Run
    again (on a copy: the fixture's folder is shared), it makes no demonstrations (they come from
    the cache) and repeats the summary."""
    out, summary = sft_run
    argv = ["--stage", "sft", "--out", out] + TINY
    policy, ck = L.load_checkpoint(os.path.join(out, "sft.pt"), "cpu", "")
    assert ck["stage"] == "sft" and ck["step"] == 25 and not ck.get("interrupted")
    assert ck["config"] == dataclasses.asdict(L.parse_args(argv))
    [group] = ck["optimizer"]["param_groups"]
    assert group["initial_lr"] == 2e-3 and group["lr"] == 0.0          # decayed to 0 at the end
    with open(os.path.join(out, "sft.jsonl")) as f:
        records = [json.loads(x) for x in f]
    steps = [r for r in records if "step" in r]
    assert [r["step"] for r in steps] == list(range(1, 26)) and len(records) == 26
    np.testing.assert_allclose([r["lr"] for r in steps], [2e-3 * (1 - k / 25) for k in range(25)],
                               rtol=1e-12)
    loss = [r["loss"] for r in steps]
    assert summary["loss_first"] == loss[0]
    assert summary["loss_last"] == pytest.approx(np.mean(loss[-20:]))
    assert summary["loss_last"] < summary["loss_first"]
    assert records[-1] == json.loads(json.dumps(summary))
    for m in (summary["untrained"], summary["trained"]):
        assert m["episodes"] == 4 and sum(b["episodes"] for b in m["bins"].values()) == 4
    _copy_caches(out, tmp_path, ("demos-", "encoder-", "untrained.eval.json", "sft.eval.json"))
    labels, real = [], L.shared              # the work ranks share out: "demos" makes the demos
    monkeypatch.setattr(L, "shared", lambda fn, items, label, *a, **k: labels.append(label)
                        or real(fn, items, label, *a, **k))
    again = L.main(["--stage", "sft", "--out", str(tmp_path)] + TINY)
    assert "demos" not in labels                              # they come from the cache
    assert {k: v for k, v in again.items() if k != "seconds"} == {
        k: v for k, v in summary.items() if k != "seconds"
    }


def _copy_caches(src, dst, names=("demos-", "encoder-")):
    """The run folder's demonstrations and encoder (and whatever else names) into another one."""
    for f in os.listdir(src):
        if f.startswith(names):
            with open(os.path.join(src, f), "rb") as a, open(os.path.join(dst, f), "wb") as b:
                b.write(a.read())


def _sft_record(out):
    """A run folder's imitation losses and its sft.pt weights."""
    with open(os.path.join(out, "sft.jsonl")) as f:
        losses = [r["loss"] for r in map(json.loads, f) if "step" in r]
    return losses, torch.load(os.path.join(out, "sft.pt"), weights_only=True)["model"]


def _assert_same_sft(out, reference):
    (losses, weights), (ref_losses, ref_weights) = _sft_record(out), _sft_record(reference)
    np.testing.assert_allclose(losses, ref_losses, rtol=0, atol=1e-5)
    assert weights.keys() == ref_weights.keys()
    for k in weights:
        torch.testing.assert_close(weights[k], ref_weights[k], rtol=0, atol=1e-5)


def _encoder_weights(path, prefix="encoder."):
    state = torch.load(path, weights_only=True)
    state = state.get("model", state.get("encoder"))
    return (
        {k[len(prefix) :]: v for k, v in state.items() if k.startswith(prefix)} if prefix else state
    )


TINY_RL = ["--stage", "rl", "--episodes", "16", "--eval-episodes", "4", "--device", "cpu",
           "--ranks", "1"]


@pytest.fixture(scope="module")
def rl_run(sft_run):
    """A tiny RL run from the SFT fixture's sft.pt: its summary, and what each PPO pass was
    handed as the KL reference with the statistics it returned."""
    out, _ = sft_run
    passes = []
    real = L.ppo_update

    def ppo_update(policy, ref, *args):
        stats = real(policy, ref, *args)
        passes.append((ref, stats))
        return stats
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(L, "RL_STEPS", 40)                      # short rollouts: a quick test
        patch.setattr(L, "ppo_update", ppo_update)
        return L.main(TINY_RL + ["--out", out, "--episodes", "32"]), passes


def test_tiny_rl_run(sft_run, rl_run, tmp_path, monkeypatch):
    """What the tiny run was asked for: --episodes 32, so 32 // 16 = 2 updates, each a metrics line
    counting its episodes, each one PPO pass of 16 / 4 minibatches, rollouts within the 40 steps
    RL_STEPS was set to; the checkpoint of the 2 updates with the command line's config; the
    held-out tables of --eval-episodes 4, before and after; every kernel's value error on the
    same buffers, the run's correlation and rollout share from its updates; the frozen encoder
    unchanged. Then a --kernel distance run of one update (on a copy of sft.pt: the fixture's
    folder is shared) and its row."""
    out, sft = sft_run
    assert set(sft["encoder_accuracy"]) == {"object", "wall"}
    assert 0 < sft["pretrain_seconds"] < sft["seconds"]
    summary, passes = rl_run
    assert summary["episodes"] == 32 and set(summary["value_error"]) == {"all", "t<200", "t>=200"}
    for m in (summary["before"], summary["after"]):
        assert m["episodes"] == 4 and sum(b["episodes"] for b in m["bins"].values()) == 4
    assert [len(stats) for _, stats in passes] == [4, 4]       # minibatches of 4 trajectories
    # every kernel, on the same buffers
    assert set(summary["value_error_by_kernel"]) == set(L.KERNELS)
    assert summary["value_error"] == summary["value_error_by_kernel"]["timestep"]
    ck = torch.load(os.path.join(out, "rl-timestep-s30.pt"), weights_only=True)
    assert ck["stage"] == "rl" and ck["update"] == 2 and not ck.get("interrupted")
    argv = TINY_RL + ["--out", out, "--episodes", "32"]       # the rl_run fixture's
    assert ck["config"] == dataclasses.asdict(L.parse_args(argv))
    with open(os.path.join(out, "rl-timestep-s30.jsonl")) as f:
        lines = [json.loads(x) for x in f]
    ups = [x for x in lines if "update" in x]
    assert [x["update"] for x in ups] == [1, 2] and [x["episodes"] for x in ups] == [16, 32]
    assert all(0 < x["steps"] <= 40 for x in ups)
    assert {
        "sr", "ret", "loss", "kl", "entropy", "clip_frac", "ve", "ve_t<200", "ve_t>=200",
        "ve_by_kernel",
    } <= set(ups[0])
    assert lines[-1] == json.loads(json.dumps(summary)) and len(lines) == 3
    # the run's correlation: the updates' mean
    assert summary["return_correlation"] == pytest.approx(
        dict(
            timestep=np.mean([x["corr_t"] for x in ups]),
            distance=np.mean([x["corr_d"] for x in ups]),
        )
    )
    assert all(-1 <= x["corr_t"] <= 1 and -1 <= x["corr_d"] <= 1 for x in ups)
    # the run's share of time in rollouts: its updates' shares, weighted by their seconds
    seconds = np.array([x["seconds"] for x in ups])
    share = np.array([x["rollout_share"] for x in ups]) @ seconds / seconds.sum()
    assert 0 < summary["rollout_share"] < 1
    assert summary["rollout_share"] == pytest.approx(share, abs=0.01)
    # the vision encoder stays frozen: bit-identical in the pretraining cache, after SFT and RL
    [cache] = [f for f in os.listdir(out) if f.startswith("encoder-")]
    pretrained = _encoder_weights(os.path.join(out, cache), prefix="")
    for name in ("sft.pt", "rl-timestep-s30.pt"):
        after = _encoder_weights(os.path.join(out, name))
        assert after.keys() == pretrained.keys() and all(
            torch.equal(after[k], pretrained[k]) for k in after
        )
    ck = torch.load(os.path.join(out, "sft.pt"), weights_only=True)
    policy = L.Policy()
    policy.load_state_dict(ck["model"])
    # the untrained policy, seeded as stage_sft seeds it, is the one imitation began from ...
    start = L.fresh_policy(L.parse_args(TINY), torch.device("cpu"), policy.encoder)
    assert L.digest(start.state_dict()) == ck["start"]
    for name, w in start.state_dict().items():  # ... and all but the frozen encoder learned
        assert torch.equal(w, ck["model"][name]) == name.startswith("encoder."), name
    _copy_caches(out, tmp_path, ("sft.pt",))
    monkeypatch.setattr(L, "RL_STEPS", 40)
    argv = ["--stage", "rl", "--out", str(tmp_path), "--episodes", "16", "--eval-episodes", "1",
            "--kernel", "distance", "--device", "cpu", "--ranks", "1"]
    d = L.main(argv)
    assert d["row"] == "HAPO (distance, 30)" and d["sigma"] == 30 and d["episodes"] == 16
    assert d["before"]["episodes"] == d["after"]["episodes"] == 1
    ck = torch.load(tmp_path / "rl-distance-s30.pt", weights_only=True)
    assert ck["update"] == 1 and ck["config"] == dataclasses.asdict(L.parse_args(argv))
    assert d["value_error"] == d["value_error_by_kernel"]["distance"]


def test_rl_keeps_the_sft_policy_as_its_kl_reference(sft_run, rl_run):
    """Eq. (11)'s pi_ref is the SFT policy, fixed: over a tiny run of two updates the trained
    weights move, the KL to the reference is 0 at the first minibatch (the two are still one
    policy) and positive at every later one, the second update's first included (a reference
    copied anew each update would be 0 there), and both updates are handed the one reference,
    which holds sft.pt's weights at the end."""
    out, _ = sft_run
    _, passes = rl_run
    sft = torch.load(os.path.join(out, "sft.pt"), weights_only=True)["model"]
    rl = torch.load(os.path.join(out, "rl-timestep-s30.pt"), weights_only=True)["model"]
    assert any(not torch.equal(sft[k], rl[k]) for k in sft if not k.startswith("encoder."))
    kl = [s["kl"] for _, stats in passes for s in stats]
    assert len(kl) == 8 and kl[0] == pytest.approx(0, abs=1e-9) and min(kl[1:]) > 1e-7
    ref = passes[0][0]
    assert all(r is ref for r, _ in passes)
    assert ref.state_dict().keys() == sft.keys()
    assert all(torch.equal(v, sft[k]) for k, v in ref.state_dict().items())


def test_outcome_rewards_are_one_at_the_end_of_a_success():
    for success, last in ((True, 1.0), (False, 0.0)):
        r = L.outcome_rewards(dict(actions=np.ones(7, int), success=success))
        assert r.tolist() == [0.0] * 6 + [last]
    assert L.outcome_rewards(dict(actions=np.ones(1, int), success=True)).tolist() == [1.0]


def test_sparse_reward_is_the_outcome_alone(sft_run, tmp_path, monkeypatch, capsys):
    """--reward sparse (the REINFORCE++ row): each rollout's return is its success, 1 or 0. (Begun
    from an sft.pt an interrupted run left, which the stage says.)"""
    out, _ = sft_run
    ck = torch.load(os.path.join(out, "sft.pt"), weights_only=True)
    torch.save(dict(ck, interrupted=True), tmp_path / "sft.pt")
    monkeypatch.setattr(L, "RL_STEPS", 40)
    monkeypatch.setattr(L, "EVAL_STEPS", 40)
    s = L.main(TINY_RL + ["--out", str(tmp_path), "--eval-episodes", "1", "--kernel", "constant",
                          "--reward", "sparse"])
    assert f"note: {tmp_path / 'sft.pt'} is from an interrupted run" in capsys.readouterr().out
    assert s["row"] == "REINFORCE++ (sparse)" and s["reward"] == "sparse"
    with open(tmp_path / "rl-constant-sparse.jsonl") as f:
        [update] = [r for r in map(json.loads, f) if "update" in r]
    assert update["ret"] == pytest.approx(update["sr"] / 100)  # the mean return is the SR


def test_sigma_auto_trains_each_update_with_the_sigma_chosen_on_its_buffer(sft_run, tmp_path,
                                                                         monkeypatch):
    """--sigma auto: each update's advantages take the sigma auto_sigma chose on that update's whole
    buffer (its rewards, as the plain grid search of the test above checks the choice); the
    metrics record it per update and the summary counts them."""
    out, _ = sft_run
    _copy_caches(out, tmp_path, ("sft.pt",))
    monkeypatch.setattr(L, "RL_STEPS", 40)
    monkeypatch.setattr(L, "EVAL_STEPS", 40)
    chosen, used, args = [], [], []
    real_auto, real_hapo = L.auto_sigma, L.hapo_advantages
    monkeypatch.setattr(L, "auto_sigma", lambda r, *a: chosen.append((len(r), real_auto(r, *a)))
                        or args.append((r, *a)) or chosen[-1][1])
    monkeypatch.setattr(L, "hapo_advantages", lambda r, g, n, k, sigma, *a, **kw: used.append(
        (k, sigma)) or real_hapo(r, g, n, k, sigma, *a, **kw))
    s = L.main(TINY_RL + ["--out", str(tmp_path), "--episodes", "32", "--eval-episodes", "1",
                          "--sigma", "auto"])
    assert [n for n, _ in chosen] == [16, 32]                       # the buffer of each update
    with open(tmp_path / "rl-timestep-sauto.jsonl") as f:
        ups = [r for r in map(json.loads, f) if "update" in r]
    assert [float(u["sigma"]) for u in ups] == [x for _, x in chosen]
    assert used[::4] == [("timestep", x) for _, x in chosen]      # the training kernel's, first
    for r, groups, kernel, gamma, dists in args:                  # on the estimator's own inputs
        assert (kernel, gamma, len(groups), len(dists)) == ("timestep", 0.95, len(r), len(r))
    counts = {}
    for _, x in chosen:
        counts[L.sigma_text(x)] = counts.get(L.sigma_text(x), 0) + 1
    assert s["sigma_chosen"] == counts and s["sigma"] == "auto"


def test_eval_every_scores_the_policy_of_that_update(sft_run, tmp_path, monkeypatch):
    """--eval-every 1 over two updates: the held-out table after update 1 is the final table of a
    run of one update (the first update is the same in both)."""
    out, _ = sft_run
    _copy_caches(out, tmp_path, ("sft.pt",))
    monkeypatch.setattr(L, "RL_STEPS", 40)                   # short rollouts and
    monkeypatch.setattr(L, "EVAL_STEPS", 40)                 # evaluations: a quick test
    rl = TINY_RL + ["--out", str(tmp_path), "--eval-episodes", "1"]
    def first_update():
        with open(tmp_path / "rl-timestep-s30.jsonl") as f:
            recs = [json.loads(x) for x in f]
        return recs, {k: v for k, v in recs[0].items() if k not in ("seconds", "rollout_share")}
    scored = {}                                              # label: the weights it scored
    real = L.held_out
    def held_out(policy, cfg, label):
        if label.startswith("update"):                       # --eval-every's, not the records'
            scored[label] = L.digest(policy.state_dict())
        return real(policy, cfg, label)
    monkeypatch.setattr(L, "held_out", held_out)
    two = L.main(rl + ["--episodes", "32", "--eval-every", "1"])
    recs, update = first_update()
    assert [r["eval"] for r in recs if "eval" in r] == two["evals"]
    one = L.main(rl)
    assert first_update()[1] == update                       # the same first update ...
    assert [e["update"] for e in two["evals"]] == [1] and list(scored) == ["update 1"]
    weights = torch.load(tmp_path / "rl-timestep-s30.pt", weights_only=True)["model"]
    assert scored["update 1"] == L.digest(weights)           # ... so the same weights were scored
    assert {k: v for k, v in two["evals"][0].items() if k != "update"} == one["after"]


# ============================================================ appendix A: the world
# The house's physics against pymunk and hand-built layouts, the geodesic fields, the camera
# against pymunk's segment queries, the demonstrator and the oracle horizon.

# ------------------------------------------------------------ hand-built houses
def box_walls(x0, y0, x1, y1, room, doors=()):
    """Inset walls of one rectangular room; doors: (side, centre along the side) gaps of DOOR_M."""
    w, out = L.WALL_R, []
    sides = {"S": ((x0 + w, y0 + w), (x1 - w, y0 + w)), "N": ((x0 + w, y1 - w), (x1 - w, y1 - w)),
             "W": ((x0 + w, y0 + w), (x0 + w, y1 - w)), "E": ((x1 - w, y0 + w), (x1 - w, y1 - w))}
    for s, (a, b) in sides.items():
        gaps = [c for d, c in doors if d == s]
        if not gaps:
            out.append((*a, *b, room))
            continue
        c, h = gaps[0], L.DOOR_M / 2
        if s in "SN":
            out += [(a[0], a[1], c - h, a[1], room), (c + h, a[1], b[0], b[1], room)]
        else:
            out += [(a[0], a[1], a[0], c - h, room), (a[0], c + h, b[0], b[1], room)]
    return out


def two_rooms(objects=()):
    """Rooms [0,4]x[0,4] and [4,8]x[0,4], a 1 m door centred at (4, 2)."""
    walls = box_walls(0, 0, 4, 4, 0, [("E", 2.0)]) + box_walls(4, 0, 8, 4, 1, [("W", 2.0)])
    return L.House(1, 2, ("living_room", "kitchen"), ((0, 1),), tuple(walls), tuple(objects))


def hall(objects=()):
    """One open 12 m x 4 m hall (three grid cells, only the outer walls)."""
    return L.House(1, 3, ("living_room",) * 3, (), tuple(box_walls(0, 0, 12, 4, 0)), tuple(objects))


def clearance(house, pts):
    """Distance from each point (N, 2) to the nearest wall or object surface: the geometry written
    out independently of the grid and of pymunk."""
    p = np.asarray(pts, float).reshape(-1, 1, 2)
    out = np.full(len(p), np.inf)
    for x0, y0, x1, y1, _ in house.walls:              # segments of radius WALL_R
        a, b = np.array([x0, y0]), np.array([x1, y1])
        t = np.clip(((p[:, 0] - a) @ (b - a)) / ((b - a) @ (b - a)), 0, 1)
        out = np.minimum(
            out, np.linalg.norm(p[:, 0] - (a + t[:, None] * (b - a)), axis=1) - L.WALL_R
        )
    for o in house.objects:                             # axis-aligned boxes
        q = np.maximum(np.abs(p[:, 0] - (o.x, o.y)) - (o.hx, o.hy), 0)
        out = np.minimum(out, np.linalg.norm(q, axis=1))
    return out


def body_in(house, x, y, heading=0):
    b = L.Body(house)
    b.place(x, y, heading)
    return b


def view(body):
    """One frame, its seen list and its columns: render's batch of one, of the body's house."""
    img, seen, cols = L.render([body.house], [body.pose])
    return img[0], seen[0], cols[0]


# ------------------------------------------------------------ physics
def test_same_seed_same_house_frames_rewards_and_demo():
    runs = []
    for _ in range(2):
        L.episode.cache_clear()                      # rebuild everything from the seed
        env = L.NavEnv()
        obs, info = env.reset(1_000_123)
        rng, frames, rewards = np.random.default_rng(0), [obs["rgb"]], []
        for _ in range(40):
            obs, r, te, tr, _ = env.step(int(rng.integers(1, 4)))
            frames.append(obs["rgb"])
            rewards.append(r)
        runs.append((env.house, np.stack(frames), rewards, L.demonstrate(1_000_123)))
    (h1, f1, r1, d1), (h2, f2, r2, d2) = runs
    assert h1 == h2
    assert np.array_equal(f1, f2) and r1 == r2
    assert np.array_equal(d1["actions"], d2["actions"]) and np.array_equal(
        d1["frames"], d2["frames"]
    )
    L.episode.cache_clear()
    assert L.make_house(np.random.default_rng(5)) != L.make_house(np.random.default_rng(6))


def test_agent_never_inside_a_wall_or_object():
    rng, worst, n = np.random.default_rng(1), np.inf, 0
    for seed in range(1_000_200, 1_000_212):
        house, *_, start, _ = L.episode(seed)
        body = body_in(house, *start)                 # the physics alone: no camera frames
        walked = []
        for _ in range(300):
            body.act(int(rng.choice([L.FORWARD, L.FORWARD, L.FORWARD, L.LEFT, L.RIGHT])))
            walked.append(body.pos)
        worst = min(worst, clearance(house, walked).min())
        n += len(walked)
    assert n == 3600
    assert worst >= L.AGENT_R - 2e-3, f"agent {L.AGENT_R - worst:.4f} m inside a solid"


def test_forward_moves_a_quarter_metre_in_free_space():
    b = body_in(hall(), 3.0, 2.0, heading=0)
    for k in range(1, 9):
        b.act(L.FORWARD)
        assert b.pos == pytest.approx((3.0 + 0.25 * k, 2.0), abs=1e-9)
    b = body_in(hall(), 3.0, 2.0, heading=4)      # 120 degrees
    b.act(L.FORWARD)
    assert b.pos == pytest.approx(
        (3.0 + 0.25 * math.cos(math.radians(120)), 2.0 + 0.25 * math.sin(math.radians(120))),
        abs=1e-9,
    )


def test_forward_does_not_pass_a_wall_hit_head_on():
    b = body_in(hall(), 10.5, 2.0, heading=0)       # east wall surface at x = 12 - 2 * WALL_R
    surface = 12 - 2 * L.WALL_R
    xs = []
    for _ in range(20):
        b.act(L.FORWARD)
        xs.append(b.pos[0])
    assert max(xs) + L.AGENT_R <= surface + 2e-3
    assert xs[-1] == pytest.approx(surface - L.AGENT_R, abs=2e-3)   # pressed against it, stopped
    assert b.pos[1] == pytest.approx(2.0, abs=1e-6)


def test_forward_slides_along_a_wall_hit_obliquely():
    b = body_in(hall(), 11.0, 1.0, heading=2)       # 60 degrees into the east wall
    for _ in range(6):
        b.act(L.FORWARD)
    x, y = b.pos
    surface = 12 - 2 * L.WALL_R
    assert x == pytest.approx(surface - L.AGENT_R, abs=2e-3)
    y0 = y
    b.act(L.FORWARD)                                 # in contact: only the tangential part remains
    assert b.pos[1] - y0 == pytest.approx(0.25 * math.sin(math.radians(60)), abs=5e-3)
    assert b.pos[0] == pytest.approx(x, abs=2e-3)


def test_turns_are_exactly_thirty_degrees():
    house = hall([L.Obj("sofa", 6.0, 3.5, 0.7, 0.3)])
    b = body_in(house, 5.0, 2.0, heading=0)
    first, *_ = view(b)
    b.act(L.LEFT)
    assert b.heading * L.TURN_DEG == 30
    b.act(L.RIGHT), b.act(L.RIGHT)
    assert b.heading * L.TURN_DEG % 360 == 330
    for _ in range(13):
        b.act(L.LEFT)
    again, *_ = view(b)                                # a full turn: the very same picture
    assert b.heading == 0 and np.array_equal(first, again)
    assert b.pos == (5.0, 2.0)


def test_occupancy_grid_matches_pymunk():
    house = L.episode(1_000_007)[0]
    grid = L.Grid(house)
    space = L.Body(house).space
    pts = grid.centers.reshape(-1, 2)
    solid = pymunk.ShapeFilter(mask=L.WALLS | L.OBJS)
    hit = np.array(
        [space.point_query_nearest(tuple(p), L.AGENT_R, solid) is not None for p in pts.tolist()]
    )
    assert np.mean(hit) > 0.1
    free = grid.free.ravel()
    # pymunk: something within AGENT_R of the centre <=> the disc does not fit (boundary ties aside)
    assert np.mean(free == ~hit) > 0.999
    assert np.array_equal(free, clearance(house, pts) >= L.AGENT_R)       # the geometry written out


# ------------------------------------------------------------ geodesics
def test_geodesic_field_on_a_hand_built_layout():
    grid = L.Grid(two_rooms())
    # cell centres sit at odd multiples of it
    c = L.CELL / 2
    field = grid.field_to([(2 + c, 2 + c)])
    d = lambda x, y: grid.lookup(field, [(x, y)])[0]
    assert d(2 + c, 2 + c) == pytest.approx(0.0, abs=1e-9)
    assert d(3.5 + c, 2 + c) == pytest.approx(1.5, abs=1e-9)     # straight, axis-aligned: exact
    assert d(6 + c, 2 + c) == pytest.approx(4.0, abs=1e-9)       # straight through the door
    assert d(3 + c, 3 + c) == pytest.approx(math.sqrt(2), abs=1e-9)   # diagonal: exact too
    # Around the door jamb: the taut path touches the inflated jamb end (4, 1.5 + r + WALL_R).
    # An 8-connected grid is at most 1 / cos(22.5 deg) longer than the true geodesic.
    jamb = 1.5 + L.AGENT_R + L.WALL_R
    taut = math.dist((2 + c, 2 + c), (4, jamb)) + math.dist((4, jamb), (5.5 + c, 0.5 + c))
    assert taut - 0.05 <= d(5.5 + c, 0.5 + c) <= taut / math.cos(math.radians(22.5)) + 0.05
    # Behind the wall: 1.2 m away in a straight line, but the way round goes through the door.
    top = 2.5 - L.AGENT_R - L.WALL_R
    a, b = (3.25 + c, 3.5 + c), (4.5 + c, 3.5 + c)
    around = math.dist(a, (4, top)) + math.dist((4, top), b)
    assert math.dist(a, b) < 1.5 < around
    # a steep approach to a 1 m doorway is where 0.25 m cells are coarsest (see Grid's docstring)
    assert around - 0.05 <= grid.lookup(grid.field_to([a]), [b])[0] <= 1.25 * around
    # No door: the other room is unreachable.
    sealed = L.House(
        1,
        2,
        ("living_room", "kitchen"),
        (),
        tuple(box_walls(0, 0, 4, 4, 0) + box_walls(4, 0, 8, 4, 1)),
        (),
    )
    g2 = L.Grid(sealed)
    assert np.isinf(g2.lookup(g2.field_to([(2.0, 2.0)]), [(6.0, 2.0)])[0])


def test_goal_distance_is_to_the_object_surface():
    house = two_rooms([L.Obj("toilet", 7.0, 2.0, 0.3, 0.3)])
    grid = L.Grid(house)
    goal = L.goal_fields(grid, house, ["toilet"])[0]
    # at cell centres, straight through the door
    c = L.CELL / 2
    assert grid.lookup(goal, [(5 + c, 2 + c)])[0] == pytest.approx(7.0 - 0.3 - (5 + c), abs=1e-9)
    assert grid.lookup(goal, [(1 + c, 2 + c)])[0] == pytest.approx(7.0 - 0.3 - (1 + c), abs=1e-9)


# ------------------------------------------------------------ camera
def _direction(rgb):
    v = np.asarray(rgb, float)
    return v / np.linalg.norm(v)


def test_camera_shows_the_object_in_front_and_the_wall_above_it():
    house = hall([L.Obj("sofa", 11.6, 2.0, 0.3, 0.7)])             # against the east wall
    img, seen, cols = view(body_in(house, 9.5, 2.0, heading=0))
    centre = img[:, L.IMG_W // 2 - 2:L.IMG_W // 2 + 2].astype(float)
    f, z_obj, z_wall = L.FOCAL, 11.3 - 9.5, 11.9 - 9.5
    obj_top = L.IMG_H / 2 - f * (0.9 - L.CAM_H) / z_obj            # pinhole: sofa 0.9 m high
    obj_bot = L.IMG_H / 2 + f * L.CAM_H / z_obj                     # ... standing on the floor
    wall_top = L.IMG_H / 2 - f * (L.WALL_H - L.CAM_H) / z_wall
    rows = np.arange(L.IMG_H) + 0.5
    band = (rows >= obj_top + 0.5) & (rows < obj_bot - 0.5)
    above, floor = (rows < obj_top - 0.5) & (rows >= wall_top + 0.5), rows >= obj_bot + 0.5
    assert band.sum() > 10 and above.sum() > 3 and floor.sum() > 1
    sofa, wall = _direction(L.OBJECTS["sofa"][0]), _direction(L.ROOM_TYPES["living_room"][0])
    for px in centre[band].reshape(-1, 3):
        assert _direction(px) @ sofa > 0.999
    for px in centre[above].reshape(-1, 3):
        assert _direction(px) @ wall > 0.999
    assert all(_direction(px) @ _direction(L.FLOOR) > 0.999 for px in centre[floor].reshape(-1, 3))
    assert {c for c, *_ in seen} == {"sofa"}
    # a face square to the view has one depth across the columns that see it: no fish-eye
    r = int(L.IMG_H / 2 + 2)                                        # a row inside the sofa band
    on = [c for c in range(L.IMG_W) if _direction(img[r, c]) @ sofa > 0.999]
    assert len(on) > 8 and len({tuple(img[r, c]) for c in on}) == 1
    # the columns' labels say the same: the sofa where its colour is, at its depth, the wall behind
    sofa_cols = np.flatnonzero(cols[:, 0] == list(L.OBJECTS).index("sofa"))
    assert set(on) <= set(sofa_cols) and np.all(cols[cols[:, 0] < 0, 2] == np.inf)
    np.testing.assert_allclose(cols[on, 2], z_obj, atol=1e-3)
    # the edges see the side walls
    np.testing.assert_allclose(cols[8:-8, 3], z_wall, atol=1e-3)
    assert np.all(cols[:, 1] == list(L.ROOM_TYPES).index("living_room"))


def pymunk_columns(body, house):
    """The camera's columns as pymunk itself sees them, one segment query per column: the nearest
    solid; if it is an object, a walls-only query for the wall behind. (IMG_W, 4) as render's."""
    x, y = body.pos
    walls = {tuple(w[:4]): w[4] for w in house.walls}
    out, ray = [], 100.0
    for a in math.radians(body.heading * L.TURN_DEG) + L.COL_ANGLES:
        end, row = (x + ray * math.cos(a), y + ray * math.sin(a)), [-1, -1, np.inf, np.inf]
        hit = body.space.segment_query_first(
            (x, y), end, 0.0, pymunk.ShapeFilter(mask=L.WALLS | L.OBJS)
        )
        if isinstance(hit.shape, pymunk.Poly):
            c = hit.shape.bb.center()
            o = min(house.objects, key=lambda o: math.dist((o.x, o.y), c))
            row[0], row[2] = list(L.OBJECTS).index(o.cat), hit.alpha * ray
            hit = body.space.segment_query_first((x, y), end, 0.0, pymunk.ShapeFilter(mask=L.WALLS))
        room = walls[(hit.shape.a.x, hit.shape.a.y, hit.shape.b.x, hit.shape.b.y)]
        row[1], row[3] = list(L.ROOM_TYPES).index(house.types[room]), hit.alpha * ray
        out.append(row)
    out = np.array(out)
    out[:, 2:] *= np.cos(L.COL_ANGLES)[:, None]                        # perpendicular depths
    return out


def random_bodies(houses, k, rng):
    """k bodies at random free poses and headings in each house, shuffled: (house, body) pairs."""
    views = []
    for house in houses:
        free = np.argwhere(L.Grid(house).free)
        for iy, ix in free[rng.integers(len(free), size=k)]:
            x, y = (ix + rng.uniform(0.25, 0.75)) * L.CELL, (iy + rng.uniform(0.25, 0.75)) * L.CELL
            views.append((house, body_in(house, x, y, int(rng.integers(12)))))
    return [views[i] for i in rng.permutation(len(views))]


def render_batches(views, size):
    """render over views (house, body) in batches of `size`, several houses in each."""
    out = []
    for s in range(0, len(views), size):
        batch = views[s:s + size]
        out += zip(*L.render([h for h, _ in batch], [b.pose for _, b in batch]))
    return out


def test_camera_sees_what_pymunk_segment_queries_see():
    """render casts every ray of a batch of views at once in numpy; pymunk's own queries, one per
    column, must agree on what every column hits and how far: in 40 houses, 20 random free poses
    and headings each, rendered 16 at a time in a shuffled order (so a batch mixes houses)."""
    houses = [L.make_house(np.random.default_rng(L.TRAIN_SEEDS + s)) for s in range(40)]
    views = random_bodies(houses, 20, np.random.default_rng(0))
    cols = np.array([c for _, _, c in render_batches(views, 16)])
    ref = np.array([pymunk_columns(b, h) for h, b in views])
    np.testing.assert_array_equal(cols[..., :2], ref[..., :2])
    np.testing.assert_allclose(cols[..., 2:], ref[..., 2:], atol=1e-6)


def frame_by_hand(body, house):
    """One frame as one view's own numpy arithmetic, a column's nearest solid by argmin over that
    view's candidates alone (the camera as it was written before it was batched): the frame, the
    seen list and the columns, which the batched render must reproduce bit for bit."""
    x, y = body.pos
    lo, hi, corners, ends, jamb_of, paint = house.rays
    n = len(house.walls)
    d, inv, edges = L._RAYS[body.heading], L._INV[body.heading], L._EDGES[body.heading]
    cx, cy = corners[0] - x, corners[1] - y
    outside = [(cx * e[0] + cy * e[1] > 0).all(0) for e in edges]
    near = np.nonzero(~(outside[0] | outside[1]))[0]
    walls, objs = near[near < n], near[near >= n]
    ax, bx = (lo[0, near] - x) * inv[:, :1], (hi[0, near] - x) * inv[:, :1]
    ay, by = (lo[1, near] - y) * inv[:, 1:], (hi[1, near] - y) * inv[:, 1:]
    t_in = np.maximum(np.minimum(ax, bx), np.minimum(ay, by))
    t_out = np.minimum(np.maximum(ax, bx), np.maximum(ay, by))
    t = np.where((t_out >= t_in) & (t_out > 0), np.maximum(t_in, 0), np.inf)
    ex, ey = ends[0] - x, ends[1] - y
    jambs = np.nonzero(np.all([ex * e[0] + ey * e[1] < L.WALL_R for e in edges], 0))[0]
    ex, ey = ex[jambs], ey[jambs]
    b = d[:, :1] * ex + d[:, 1:] * ey
    q = b * b - (ex * ex + ey * ey - L.WALL_R ** 2)
    disc = np.where((q >= 0) & (b >= 0), b - np.sqrt(np.abs(q)), np.inf)
    wall_t = np.concatenate([t[:, :len(walls)], disc], 1)
    obj_t = np.concatenate([t[:, len(walls):], np.full((L.IMG_W, 1), np.inf)], 1)
    wi, oi = wall_t.argmin(1), obj_t.argmin(1)
    cols = np.arange(L.IMG_W)
    wall_d, obj_d = wall_t[cols, wi], obj_t[cols, oi]
    wi = np.concatenate([walls, jamb_of[jambs]])[wi]
    oi = np.append(objs, len(paint) - 1)[oi] - n
    obj_c = np.where(obj_d < wall_d, paint[n + oi], -1)
    c = np.nonzero(obj_c >= 0)[0]
    idx = oi[c].tolist()
    seen = list(zip([house.objects[i].cat for i in idx], (x + obj_d[c] * d[c, 0]).tolist(),
                    (y + obj_d[c] * d[c, 1]).tolist(), idx))
    wall_z = np.maximum(wall_d * np.cos(L.COL_ANGLES), 1e-3)
    obj_z = np.where(obj_c >= 0, obj_d, np.inf) * np.cos(L.COL_ANGLES)
    wall_c = paint[wi]
    rows = np.arange(L.IMG_H)[:, None] + 0.5
    img = np.where(rows < L.IMG_H / 2, L.CEILING, L.FLOOR)[:, None, :].repeat(L.IMG_W, 1)
    img = img.astype(np.uint8)
    for z, h, k in ((wall_z, L.WALL_H, wall_c), (obj_z, L.HEIGHTS[obj_c], obj_c)):
        top = L.IMG_H / 2 - L.FOCAL * (h - L.CAM_H) / z
        bot = L.IMG_H / 2 + L.FOCAL * L.CAM_H / z
        colour = (L.PALETTE[k, :3] * (1 / (1 + 0.12 * z))[:, None]).astype(np.uint8)
        img = np.where(((rows >= top) & (rows < bot))[..., None], colour, img)
    n_walls = 2 * len(L.ROOM_TYPES)
    labels = np.stack([np.where(obj_c >= 0, obj_c - n_walls, -1), wall_c // 2, obj_z, wall_z], 1)
    return img, seen, labels


@pytest.mark.parametrize("size", [1, 5, 16])
def test_a_batch_renders_each_view_as_one_view_by_hand_bit_for_bit(size):
    """The batched render, on 272 random views in 31 houses rendered `size` at a time with houses
    mixed, gives each view the very bytes, seen list and columns of frame_by_hand: batching and
    its bookkeeping (the views' candidates in one list, the segmented min, ties to the first
    candidate as argmin breaks them) change no number."""
    houses = [L.make_house(np.random.default_rng(L.TRAIN_SEEDS + 100 + s)) for s in range(30)]
    # and ties: every wall twice, of two rooms' colours, and two objects in one place; each
    # view's argmin shows the first of a pair, so must the batch
    twice = tuple(box_walls(0, 0, 12, 4, 0)) + tuple(box_walls(0, 0, 12, 4, 1))
    ties = L.House(1, 3, ("living_room", "bedroom", "office"), (), twice,
                   (L.Obj("sofa", 6.0, 3.0, 0.7, 0.3), L.Obj("bed", 6.0, 3.0, 0.7, 0.3)))
    views = random_bodies(houses + [ties] * 4, 8, np.random.default_rng(size))
    for (house, body), (img, seen, cols) in zip(views, render_batches(views, size)):
        ref_img, ref_seen, ref_cols = frame_by_hand(body, house)
        assert img.dtype == np.uint8 and img.shape == (L.IMG_H, L.IMG_W, 3)
        np.testing.assert_array_equal(img, ref_img)
        assert seen == ref_seen
        np.testing.assert_array_equal(cols, ref_cols)


@pytest.mark.parametrize("strips", [4, 8])
def test_strip_labels_are_shares_and_log_depths_of_the_columns(strips):
    """The pretraining labels of a strip, computed here from the columns by hand."""
    W = L.IMG_W // strips
    rng = np.random.default_rng(0)
    cols = np.stack(
        [
            rng.integers(-1, len(L.OBJECTS), (3, L.IMG_W)),
            rng.integers(0, len(L.ROOM_TYPES), (3, L.IMG_W)),
            rng.uniform(0.3, 5, (3, L.IMG_W)),
            rng.uniform(0.3, 9, (3, L.IMG_W)),
        ],
        -1,
    )
    cols[..., 2] = np.where(cols[..., 0] < 0, np.inf, cols[..., 2])
    cols[0, :W, 0] = -1                                                 # a strip showing no object
    y = L.strip_labels(cols, strips)
    assert y.shape == (3, strips, L.LABELS)
    o = len(L.OBJECTS) + 1
    for n in range(3):
        for p in range(strips):
            c = cols[n, p * W:(p + 1) * W]
            for k in range(-1, len(L.OBJECTS)):
                assert y[n, p, k + 1] == pytest.approx(np.mean(c[:, 0] == k))
            for k in range(len(L.ROOM_TYPES)):
                assert y[n, p, o + k] == pytest.approx(np.mean(c[:, 1] == k))
            assert y[n, p, -2] == pytest.approx(np.mean(np.log(c[:, 3])), abs=1e-5)
            shows = c[:, 0] >= 0
            assert y[n, p, -1] == pytest.approx(
                np.mean(np.log(c[shows, 2])) if shows.any() else 0.0, abs=1e-5
            )
    assert y[0, 0, 0] == 1.0 and y[0, 0, -1] == 0.0


def test_camera_wall_colour_and_slice_height_shrink_with_distance():
    house = hall()
    heights, brightness = [], []
    for z in (4.0, 6.0, 8.0):
        img, seen, _ = view(body_in(house, 11.9 - z, 2.0, heading=0))
        col = img[:, L.IMG_W // 2].astype(float)
        wall = np.array(
            [_direction(px) @ _direction(L.ROOM_TYPES["living_room"][0]) > 0.999 for px in col]
        )
        heights.append(wall.sum())
        brightness.append(col[wall].mean())
        # pinhole slice height
        assert abs(wall.sum() - L.FOCAL * L.WALL_H / z) <= 1.5, (z, wall.sum())
        assert not seen
    assert heights[0] > heights[1] > heights[2] and brightness[0] > brightness[1] > brightness[2]


# ------------------------------------------------------------ demonstrator, horizons
def test_demonstrator_succeeds_within_the_budget(demos):
    assert np.mean([d["success"] for d in demos]) >= 0.95
    assert all(len(d["frames"]) == len(d["actions"]) <= L.EVAL_STEPS for d in demos)


def test_demonstrator_never_peeks_at_where_the_target_is():
    """Its actions are a function of the floor plan and its own camera only: scrambling the hidden
    truth (the goal field, where the target objects are listed) changes none of them; and it calls
    STOP only while looking at the target."""
    for seed in (1_000_430, 1_000_434, 1_000_436, 1_000_439, 1_000_440, 1_000_442, 1_000_443,
                 1_000_445):  # 25-176 steps, 0-2 checks; the last ends beside it, not facing it
        ref = L.demonstrate(seed)
        env = L.NavEnv()
        env.reset(seed)
        rng = np.random.default_rng(seed)
        env.goal = rng.uniform(0, 30, env.goal.shape)
        env.house = L.House(
            env.house.rows, env.house.cols, env.house.types, env.house.doors, env.house.walls,
            tuple(
                L.Obj(o.cat, o.x + 100, o.y - 100, o.hx, o.hy) if o.cat == env.category else o
                for o in env.house.objects
            ),
        )
        demo, actions = L.Demonstrator(env, np.random.default_rng(seed + 12345)), []
        for t in range(len(ref["actions"])):
            actions.append(demo.act())
            if actions[-1] == L.STOP:
                assert any(c == env.category for c, *_ in env.seen)
            env.step(actions[-1])
        assert actions == ref["actions"].tolist()


def _close_visits(seeds):
    """Non-target objects the demonstrator came within 1 m of (box surface) while seeing them."""
    n = 0
    for seed in seeds:
        env, close = L.NavEnv(), set()
        env.reset(seed)
        demo = L.Demonstrator(env, np.random.default_rng(seed + 12345))
        while not env.done:
            a = demo.act()
            x, y = env.body.pos
            for c, _, _, i in env.seen:
                o = env.house.objects[i]
                if (
                    c != env.category
                    and math.hypot(max(abs(x - o.x) - o.hx, 0), max(abs(y - o.y) - o.hy, 0)) < 1.0
                ):
                    close.add((seed, i))
            env.step(a)
        n += len(close)
    return n


def test_demonstrator_walks_up_to_other_objects_without_stopping(monkeypatch):
    """Close looks at non-target objects (which never end in STOP: the test above) are what make
    the instruction necessary to imitate STOP; the checking behaviour doubles them."""
    seeds = range(1_000_700, 1_000_712)
    checked = _close_visits(seeds)
    monkeypatch.setattr(L, "CHECK_P", 0.0)
    assert checked >= 1.8 * _close_visits(seeds) > 0


def test_grounding_label_is_the_target_colour_in_the_frame(demos):
    """A demonstration's `sees` flags the frames whose pixels show the target's colour (at any
    distance shading: a scalar multiple of it), computed here from the pixels alone."""
    agree, n = 0, 0
    for d in demos:
        cat = L.CATEGORIES[d["cat"]]
        if cat in ("tv_monitor", "toilet"):  # greys: walls of the same hue exist
            continue
        c = np.array(L.OBJECTS[cat][0], float)
        px = d["frames"].reshape(len(d["frames"]), -1, 3).astype(float)
        s = (px @ c) / (c @ c)                                      # best shading factor per pixel
        fits = (np.abs(px - s[..., None] * c).max(-1) <= 1.0) & (s > 0.05)
        agree += int((fits.any(1) == d["sees"]).sum())
        n += len(d["frames"])
    assert n > 1000 and agree / n >= 0.995, agree / n


def _field_at(grid, fld, x, y):
    """A field's value at a point, as the grid defines it between cells: the least, over the 3 x 3
    cells around it, of the cell's value plus the straight line to its centre."""
    cx, cy = math.floor(x / L.CELL), math.floor(y / L.CELL)
    return min((fld[j, i] + math.hypot((i + 0.5) * L.CELL - x, (j + 0.5) * L.CELL - y)
                for j in range(cy - 1, cy + 2) for i in range(cx - 1, cx + 2)
                if 0 <= i < grid.nx and 0 <= j < grid.ny), default=math.inf)


def _follow(house, grid, goal, start):
    """A shortest-path follower written out: each step, of the 12 headings' 0.25 m steps that the
    agent's disc sweeps freely (pymunk's own query), the one landing lowest on the goal field, 0.02
    m a turn breaking near-ties (the first of equals); FORWARD when facing it, else turn the short
    way (left when both are); STOP within 0.75 m, or within 0.9 m when no step gets closer.
    Returns its forward moves, its turns and the body where it stopped."""
    body, n = body_in(house, *start), 360 // L.TURN_DEG
    solid = pymunk.ShapeFilter(mask=L.WALLS | L.OBJS)
    forward = turns = 0
    while True:
        x, y = body.pos
        here, value = _field_at(grid, goal, x, y), []
        for h in range(n):
            th = math.radians(h * L.TURN_DEG)
            p = (x + L.STEP_M * math.cos(th), y + L.STEP_M * math.sin(th))
            free = body.space.segment_query_first((x, y), p, L.AGENT_R - 0.01, solid) is None
            value.append(_field_at(grid, goal, *p) if free else math.inf)
        if here <= L.SUCCESS_M - 0.25 or (here < L.SUCCESS_M - 0.1 and min(value) >= here):
            return forward, turns, body
        away = [min((h - body.heading) % n, (body.heading - h) % n) for h in range(n)]
        best = min(range(n), key=lambda h: value[h] + 0.02 * away[h])
        if best == body.heading:
            body.act(L.FORWARD)
            forward += 1
        else:
            left = (best - body.heading) % n
            body.act(L.LEFT if left <= n - left else L.RIGHT)
            turns += 1


def test_oracle_horizon_is_twice_a_shortest_path_follower():
    """The paper's oracle horizon: 2 x the steps a shortest-path oracle takes (its moves, its turns
    and its STOP), here a follower written out in this file (not episode()'s loop), on episodes of
    each bin (18, 150, 324 and 334 steps; one of 51 turns). Where it stops, the straight distance
    to the target's surface is within the success radius, and its forward moves cover at least the
    straight distance it closed (geometry alone, not the field)."""
    for seed in (L.EVAL_SEEDS + 9, 1_000_035, L.EVAL_SEEDS + 58, L.EVAL_SEEDS + 52):
        house, grid, cat, goal, start, oracle = L.episode(seed)
        forward, turns, body = _follow(house, grid, goal, start)
        assert oracle == 2 * (forward + turns + 1), seed

        def straight(x, y):  # to the nearest target's box surface
            return min(math.hypot(max(abs(x - o.x) - o.hx, 0), max(abs(y - o.y) - o.hy, 0))
                       for o in house.objects if o.cat == cat)
        assert straight(*body.pos) <= L.SUCCESS_M, seed
        assert forward * L.STEP_M >= straight(*start[:2]) - straight(*body.pos) - 1e-9, seed


# ============================================================ appendix B: the machinery
# Caches, ranks (torch.distributed on localhost) against one process, Ctrl-C, the returns'
# correlation, evaluation records and the table, bad checkpoints and options as one clear line,
# pictures, the bench.

# ------------------------------------------------------------ caches
def test_each_setting_a_cache_depends_on_changes_its_key_and_no_other_does(monkeypatch):
    cfg = L.parse_args(TINY)
    enc, demos = L.encoder_key(cfg), L.demos_key(cfg)
    for name, value in (("seed", 4), ("views", 301), ("pretrain_steps", 31), ("strips", 2)):
        assert L.encoder_key(dataclasses.replace(cfg, **{name: value})) != enc, name
    for name, value in (("seed", 4), ("demos", 7)):
        assert L.demos_key(dataclasses.replace(cfg, **{name: value})) != demos, name
    for name, value in (("sft_steps", 26), ("lr", 1e-3), ("delta", 0.99), ("kernel", "constant"),
                        ("d_model", 32), ("batch", 2), ("out", "elsewhere")):
        other = dataclasses.replace(cfg, **{name: value})
        assert (L.encoder_key(other), L.demos_key(other)) == (enc, demos), name
    assert L.demos_key(dataclasses.replace(cfg, views=301, pretrain_steps=31, strips=2)) == demos
    assert L.encoder_key(dataclasses.replace(cfg, demos=7)) == enc
    monkeypatch.setattr(L, "CHECK_P", 0.4)                    # the demonstrator's, not the camera's
    assert L.demos_key(cfg) != demos and L.encoder_key(cfg) == enc
    monkeypatch.setattr(L, "FEAT", 32)                        # the encoder's
    assert L.encoder_key(cfg) != enc

    before = L.demos_key(cfg)

    class Demonstrator(L.Demonstrator):                        # an edit of the demonstrator's code
        pass
    monkeypatch.setattr(L, "Demonstrator", Demonstrator)
    assert L.demos_key(cfg) != before


def test_a_torn_encoder_cache_is_made_again(sft_run, tmp_path, capsys):
    out, _ = sft_run
    [cache] = [f for f in os.listdir(out) if f.startswith("encoder-")]
    cfg = L.parse_args(["--out", str(tmp_path)] + TINY)
    (tmp_path / cache).write_bytes(open(os.path.join(out, cache), "rb").read()[:300])   # torn
    encoder, _ = L.pretrain_encoder(cfg, torch.device("cpu"))
    assert "unreadable" in capsys.readouterr().out
    state = _encoder_weights(os.path.join(out, cache), prefix="")
    # the same seed: the same encoder
    assert all(torch.equal(v, encoder.state_dict()[k]) for k, v in state.items())


# ------------------------------------------------------------ ranks and interrupts
# A test that starts ranks bounds them: a hung rendezvous or collective fails the test after
# RANKS_TIMEOUT seconds (generous: the machine may be loaded) and leaves no process running.
RANKS_TIMEOUT = 300


def _launch(fn, n, *args):
    """L.launch(fn, n, *args) under a watchdog: ranks still running after RANKS_TIMEOUT are killed,
    which launch reports as a dead rank, and the test fails saying so."""
    fired = threading.Event()

    def kill():
        fired.set()
        for p in multiprocessing.active_children():    # the ranks launch started
            p.kill()
    watchdog = threading.Timer(RANKS_TIMEOUT, kill)
    watchdog.start()
    try:
        return L.launch(fn, n, *args)
    finally:
        watchdog.cancel()
        if fired.is_set():
            pytest.fail(f"ranks still running after {RANKS_TIMEOUT} s (a hung rendezvous?): killed")


def _kill_group(p):
    """SIGKILL to a child started in a session of its own, and to its process group with it (a
    launcher's ranks): nothing is left running."""
    with contextlib.suppress(ProcessLookupError):
        os.killpg(p.pid, signal.SIGKILL)


def _communicate(procs):
    """Each child's (stdout, stderr) once all have ended; should any still run after RANKS_TIMEOUT,
    all are killed with their groups and the test fails."""
    fired = threading.Event()

    def kill():
        fired.set()
        for p in procs:
            _kill_group(p)
    watchdog = threading.Timer(RANKS_TIMEOUT, kill)
    watchdog.start()
    try:
        outs = [p.communicate() for p in procs]
    finally:
        watchdog.cancel()
    if fired.is_set() and any(p.returncode == -signal.SIGKILL for p in procs):
        pytest.fail(f"still running after {RANKS_TIMEOUT} s (a hung rendezvous?): killed; {outs}")
    return outs


def _hapo_update():
    """Rank-side: this rank's share of 16 short rollouts (4 groups of 4), gathered; HAPO advantages;
    one PPO pass with SGD. Returns (advantages, gradient norm of each minibatch, parameters after).
    """
    pol = _walker(5)
    ref, opt = copy.deepcopy(pol).requires_grad_(False), torch.optim.SGD(pol.trainable(), lr=0.05)
    seeds, mine = [1_000_800 + i // 4 for i in range(16)], L.my_share(list(range(16)))
    trajs = L.gather_ranks(
        L.rollout(pol, [seeds[i] for i in mine], [(7, i) for i in mine], 40, 0.995, record=True)
    )
    A = L.hapo_advantages([t["rewards"] for t in trajs], [t["seed"] for t in trajs], 16)[0]
    stats = L.ppo_update(
        pol, ref, opt, trajs, A,
        np.random.default_rng(0).permutation(16),
        torch.Generator().manual_seed(0),
    )
    return (
        [a.tolist() for a in A],
        [s["grad_norm"] for s in stats],
        torch.cat([p.detach().ravel() for p in pol.trainable()]).numpy(),
    )


def test_shares_cover_every_item_once_and_balanced_shares_balance(monkeypatch):
    items, sizes = list(range(11)), [9, 1, 7, 3, 3, 8, 2, 5, 5, 1, 6]
    for n in (1, 2, 3, 4):
        monkeypatch.setattr(L, "n_ranks", lambda: n)
        cont, bal = [], []
        for r in range(n):
            monkeypatch.setattr(L, "rank", lambda: r)
            cont.append(L.my_share(items))
            bal.append(L.my_share(items, sizes))
        # each item once, in rank order
        assert sum(cont, []) == items and sorted(sum(bal, [])) == items
        assert max(len(c) for c in cont) - min(len(c) for c in cont) <= 1
        loads = [sum(sizes[i] for i in b) for b in bal]
        # no rank waits long on another
        assert max(loads) - min(loads) <= max(sizes)
    # 4 ranks: greedy, largest first
    assert [sum(sizes[i] for i in b) for b in bal] == [13, 13, 12, 12]


def _evaluated(seeds):
    pol = _walker(2)
    mine = L.my_share(seeds)
    eps = L.gather_ranks(L.rollout(pol, mine, [(0, s) for s in mine], 60, 0.995, rows=4))
    return [(e["seed"], e["actions"].tolist(), e["success"], e["spl"]) for e in eps]


def _update_evaluation_and_imitation(out=None):
    """Rank-side: one start of two ranks for the test below's three checks; out: the folder of a
    --ranks 2 imitation run (the stage main launches), none in the one process."""
    if out:
        argv = ["--stage", "sft", "--out", out] + MANY_RANKS + ["--ranks", "2"]
        L.run_stage(L.parse_args(argv), torch.device("cpu"))
    return _hapo_update(), _evaluated(list(range(10)))


def test_two_ranks_make_one_process_update_evaluation_and_imitation(sft_run, tmp_path):
    """Each rank rolls out and trains on its share; gathered buffers, summed gradients and the
    minibatch-wide ClipCov make the update one process's over the same 16 trajectories. Sampling
    is keyed by episode, so the same held-out episodes come out whatever rank and row they ran
    in. And --ranks 2 imitates as --ranks 1 does: the same losses and weights, to 1e-5."""
    out, _ = sft_run
    _copy_caches(out, tmp_path)
    (A1, norms1, params1), episodes = _update_evaluation_and_imitation()
    ranks = _launch(_update_evaluation_and_imitation, 2, str(tmp_path))
    updates = [u for u, _ in ranks]
    # the same advantages on every rank
    assert updates[0][0] == updates[1][0]
    for a, b in zip(A1, updates[0][0]):
        np.testing.assert_allclose(a, b, atol=1e-5)
    np.testing.assert_allclose(updates[0][1], norms1, rtol=1e-5)           # the same gradients ...
    assert np.array_equal(updates[0][2], updates[1][2])                    # ... so identical ranks
    np.testing.assert_allclose(updates[0][2], params1, atol=1e-5)
    assert ranks[0][1] == episodes
    _assert_same_sft(str(tmp_path), out)


def _failing_rl(out):
    real = L.rollout
    def rollout(*a, **k):  # rank 1 breaks in its second training update
        if L.rank() == 1 and a[3] == L.RL_STEPS and a[2][0][1] == 2:
            raise RuntimeError("simulated failure\nsecond line")
        return real(*a, **k)
    L.rollout = rollout
    return L.run_stage(
        L.parse_args(["--stage", "rl", "--out", out, "--episodes", "64", "--eval-episodes", "2"]),
        torch.device("cpu"),
    )


def test_a_failing_rank_ends_the_run_with_one_line_and_keeps_the_checkpoint(sft_run, tmp_path):
    """The other ranks are stopped at once, not asked to save: the RL checkpoint of an earlier run
    is neither overwritten by a half-trained policy nor torn."""
    out, _ = sft_run
    _copy_caches(out, tmp_path, ("sft.pt",))
    earlier = (tmp_path / "sft.pt").read_bytes()      # stands for an earlier run's rl checkpoint
    (tmp_path / "rl-timestep-s30.pt").write_bytes(earlier)
    with pytest.raises(SystemExit) as e:
        _launch(_failing_rl, 2, str(tmp_path))
    assert e.value.code == "error: rank 1 failed: RuntimeError: second line"
    assert (tmp_path / "rl-timestep-s30.pt").read_bytes() == earlier
    assert not [f for f in os.listdir(tmp_path) if ".tmp" in f]


MANY_RANKS = TINY[:-2]  # TINY without its --ranks 1


def test_torchrun_ranks_train_what_one_process_trains(sft_run, tmp_path, monkeypatch, capsys):
    """Started as torchrun starts it (WORLD_SIZE, RANK, MASTER_ADDR, MASTER_PORT; gloo on
    localhost), two processes make the imitation losses and weights of one (to 1e-5), and write
    one demonstration cache; more ranks than an update can split is one line."""
    out, _ = sft_run
    _copy_caches(out, tmp_path, ("encoder-",))        # the demonstrations are made here
    with socket.socket() as sock:                      # a free port on localhost
        sock.bind(("127.0.0.1", 0))
        port = str(sock.getsockname()[1])
    argv = [sys.executable, L.__file__, "--stage", "sft", "--out", str(tmp_path)] + MANY_RANKS

    def env(rank, world):
        return dict(os.environ, WORLD_SIZE=str(world), RANK=str(rank), LOCAL_RANK=str(rank),
                    MASTER_ADDR="127.0.0.1", MASTER_PORT=port)
    procs = [subprocess.Popen(argv, env=env(r, 2), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                              text=True, start_new_session=True) for r in range(2)]
    outs = _communicate(procs)                         # a rank left alone: fail, never orphan it
    assert [p.returncode for p in procs] == [0, 0], outs
    _assert_same_sft(str(tmp_path), out)
    assert len([f for f in os.listdir(tmp_path) if f.startswith("demos-")]) == 1
    assert not [f for f in os.listdir(tmp_path) if ".tmp" in f]
    for k in ("WORLD_SIZE", "RANK", "LOCAL_RANK", "MASTER_ADDR", "MASTER_PORT"):
        monkeypatch.setenv(k, env(0, 5)[k])           # in this process: it ends before a rank
    monkeypatch.setattr(L, "_rank_main", lambda *a: pytest.fail("a rank of 5 was started"))
    capsys.readouterr()
    with pytest.raises(SystemExit) as five:
        L.main(argv[2:])
    assert five.value.code.startswith("error: 5 ranks") and "\n" not in five.value.code
    assert capsys.readouterr().err == ""                # the exit's line is all stderr gets


@pytest.mark.parametrize("stage, ranks", [("sft", 1), ("sft", 2), ("rl", 2)])
def test_ctrl_c_saves_a_loadable_checkpoint(sft_run, tmp_path, stage, ranks):
    """SIGINT after the first progress line of training: the run ends within a minute with one
    notice, leaving a whole checkpoint of the steps done and no temporary file. sft runs as one
    process and as the launcher's ranks; rl's save is the same code under either, run here under
    the launcher."""
    out, _ = sft_run
    _copy_caches(out, tmp_path, ("demos-", "encoder-", "sft.pt"))
    long = ["--sft-steps", "100000"] if stage == "sft" else ["--episodes", "160000"]
    argv = [sys.executable, "-u", L.__file__, "--stage", stage, "--out", str(tmp_path)]
    argv += MANY_RANKS + long + ["--eval-episodes", "1", "--ranks", str(ranks)]
    # in a session of its own: the launcher and its ranks are one group to kill
    p = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         start_new_session=True)
    watchdog = threading.Timer(RANKS_TIMEOUT, _kill_group, (p,))  # one that never trains fails
    watchdog.start()
    try:                                               # the first line of training's progress
        started = any(line.startswith(f"[{stage}] ") for line in p.stdout)
        assert started, p.communicate()[1]
        p.send_signal(signal.SIGINT)
        try:
            _, err = p.communicate(timeout=60)
        except subprocess.TimeoutExpired:
            _kill_group(p)
            pytest.fail(f"still running a minute after SIGINT: {p.communicate()[1]}")
    finally:
        watchdog.cancel()
        if p.poll() is None:                           # failed midway: leave nothing running
            _kill_group(p)
    unit = "step" if stage == "sft" else "update"
    assert p.returncode == 1 and f"interrupted at {unit} " in err, err
    k = int(err.split(f"interrupted at {unit} ")[1].split(":")[0])
    name = "sft.pt" if stage == "sft" else "rl-timestep-s30-seed3.pt"     # TINY's --seed 3
    assert err.strip().endswith(f"checkpoint saved to {tmp_path / name}")
    _, ck = L.load_checkpoint(str(tmp_path / name), torch.device("cpu"), "")
    assert ck[unit] == k >= 1 and ck["interrupted"]
    assert not [f for f in os.listdir(tmp_path) if ".tmp" in f]


def test_a_second_ctrl_c_does_not_cut_a_ranks_save_short(tmp_path):
    """At a second Ctrl-C the launcher sends its ranks SIGTERM, which a rank does not handle
    (SIG_DFL: a sibling failed, stop unsaved); save_interrupted ignores it until it has saved."""
    code = f"""if True:
        import os, signal, sys, torch
        sys.path.insert(0, {os.path.dirname(L.__file__)!r})
        import longnav as L
        signal.signal(signal.SIGTERM, signal.SIG_DFL)                # as in a rank
        real = L.save_checkpoint
        def save(*a, **k):
            os.kill(os.getpid(), signal.SIGTERM)                     # the launcher's, mid-save
            real(*a, **k)
        L.save_checkpoint = save
        c = L.Config()
        policy = L.Policy(c.d_model, c.layers, c.heads, c.strips)
        opt = torch.optim.Adam(policy.parameters())
        L.save_interrupted({str(tmp_path / "rl.pt")!r}, policy, opt, c, "update", 3)"""
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert p.returncode == 1, (p.returncode, p.stderr)               # -15: killed mid-save
    assert p.stderr.strip() == f"interrupted at update 3: checkpoint saved to {tmp_path}/rl.pt"
    ck = torch.load(tmp_path / "rl.pt", weights_only=True)
    assert ck["update"] == 3 and ck["interrupted"]


def test_a_write_cut_off_keeps_the_old_file_and_leaves_no_temporary_one(tmp_path):
    path = tmp_path / "sft.pt"
    path.write_bytes(b"the earlier run's")

    def write(f):
        f.write(b"half")
        raise KeyboardInterrupt
    with pytest.raises(KeyboardInterrupt):
        L.save_atomic(str(path), write)
    assert os.listdir(tmp_path) == ["sft.pt"] and path.read_bytes() == b"the earlier run's"


def _each_rank_exits(out):  # every rank meets the same one-line error, rank 1 first
    if L.rank() == 0:
        time.sleep(5)
    sys.exit(f"error: nothing to read in {out}")


def test_an_error_every_rank_meets_is_said_once_whichever_rank_says_it_first(tmp_path):
    """A missing checkpoint, say: each rank exits with the same line; rank 0, stopped before it
    could say it, does not make it a dead rank's."""
    with pytest.raises(SystemExit) as e:
        _launch(_each_rank_exits, 2, str(tmp_path))
    assert e.value.code == f"error: nothing to read in {tmp_path}"


def test_an_interrupt_a_finalizer_swallows_is_raised_at_the_next_progress_line(monkeypatch):
    """A signal can arrive while pymunk frees a space (a finalizer: Python prints the exception
    and goes on); the run must still stop, and a second signal must not cut its saving short."""
    monkeypatch.setattr(L, "_interrupted", False)
    swallowed = []
    monkeypatch.setattr(sys, "unraisablehook", lambda u: swallowed.append(u.exc_type))

    monkeypatch.setattr(signal, "signal", lambda *a: None)  # this process's handlers stay
    L.catch_interrupts(signal.SIG_DFL)                # as a program or a rank: not printed

    class Freed:
        def __del__(self):
            L._interrupt(signal.SIGINT, None)         # the signal, inside the finalizer

    class Broken:
        def __del__(self):
            raise ValueError                          # any other error is still printed
    Freed()
    Broken()
    assert swallowed == [ValueError] and L._interrupted
    progress = L.Progress(10, "x", "items")
    with pytest.raises(KeyboardInterrupt):
        progress.update(1)
    L._interrupt(signal.SIGTERM, None)                # while saving: nothing raised


# ------------------------------------------------------------ metrics, evaluation, the table
def test_the_rl_meter_records_each_kernels_plain_value_error_on_its_buffer(monkeypatch):
    """RLMeter.record: each kernel's VE, the mean |G - V| over the update's new trajectories'
    steps, V the leave-one-out regression over the whole buffer (loo_regression, G discounted
    here at the run's gamma, 0.9), split at t = 200 (Tab. Horizon); the training kernel's as ve,
    ve_t<200 and ve_t>=200; value_errors: each kernel's over every update's steps. Two updates of
    synthetic trajectories (no simulator; about a third of 201-259 steps, so that both sides of
    t = 200 hold steps) through rl_update into a buffer of 24, which drops 8 of the first update's
    at the second."""
    rng = np.random.default_rng(2)

    def rollout(policy, seeds, keys, *args, **kwargs):  # falling distances, progress rewards
        long = rng.random(len(seeds)) < 0.3
        lens = np.where(long, rng.integers(201, 260, len(seeds)), rng.integers(5, 80, len(seeds)))
        out = []
        for s, n in zip(seeds, lens):
            d = np.abs(rng.uniform(4, 20) - 0.2 * np.arange(n + 1) + rng.normal(0, 0.3, n + 1))
            out.append(dict(seed=s, actions=np.ones(n, int), dist=d, success=bool(d[-1] < 1),
                            rewards=-np.diff(d) - 0.01 + rng.normal(0, 0.1, n)))
        return out
    monkeypatch.setattr(L, "rollout", rollout)
    monkeypatch.setattr(L, "ppo_update", lambda *a: [dict(loss=0.0, kl=0.0, entropy=1.0,
                                                          clip_frac=0.0)])
    cfg = L.parse_args(["--gamma", "0.9", "--ranks", "1"])
    meter, buffer = L.RLMeter(cfg), deque(maxlen=24)
    parts = ("all", "t<200", "t>=200")
    total = {k: {p: [0.0, 0] for p in parts} for k in L.KERNELS}  # |G - V| summed, steps
    for u in (1, 2):
        trajs, est, stats, _, sigma = L.rl_update(None, None, None, cfg, buffer, u,
                                                  np.random.default_rng(u), None)
        rec = meter.record(u, buffer, trajs, est, stats, 2.0, 1.0, sigma)
        assert len(buffer) == min(16 * u, 24) and sigma == 30.0
        G = [returns(np.asarray(r), 0.9) for r, _, _ in buffer]
        new = range(len(G) - 16, len(G))                    # the update's trajectories
        assert all(np.array_equal(buffer[i][0], t["rewards"]) for i, t in zip(new, trajs))
        features = {"constant": ([np.zeros(len(g)) for g in G], every),
                    "trajectory": ([np.full(len(g), s) for g, (_, s, _) in zip(G, buffer)], same),
                    "timestep": ([np.arange(len(g)) for g in G], gaussian(30.0)),
                    "distance": ([steps_to_walk(d) for _, _, d in buffer], gaussian(30.0))}
        t = np.concatenate([np.arange(len(G[i])) for i in new])
        for kernel, (F, k) in features.items():
            V = loo_regression(G, F, k, new)
            err = np.concatenate([np.abs(G[i] - v) for i, v in zip(new, V)])
            for part, pick in zip(parts, (t >= 0, t < 200, t >= 200)):
                assert pick.any()
                assert rec["ve_by_kernel"][kernel][part] == pytest.approx(err[pick].mean(),
                                                                          rel=1e-9), kernel
                total[kernel][part][0] += err[pick].sum()
                total[kernel][part][1] += pick.sum()
        ve = rec["ve_by_kernel"]["timestep"]                # the training kernel's
        assert [rec["ve"], rec["ve_t<200"], rec["ve_t>=200"]] == [ve[p] for p in parts]
    for kernel, v in meter.value_errors().items():
        for part in parts:
            s, n = total[kernel][part]
            assert v[part] == pytest.approx(s / n, rel=1e-9), (kernel, part)


def test_return_correlation_is_pearsons():
    rng = np.random.default_rng(17)
    G, f = [rng.normal(size=n) for n in (5, 9)], [rng.uniform(size=n) for n in (5, 9)]
    g, x = np.concatenate(G), np.concatenate(f)
    expect = ((g - g.mean()) * (x - x.mean())).sum() / math.sqrt(
        ((g - g.mean()) ** 2).sum() * ((x - x.mean()) ** 2).sum()
    )
    assert L.correlation(G, f) == pytest.approx(expect, abs=1e-12)
    # a constant: no correlation, not nan
    assert L.correlation([np.ones(4)], [np.arange(4)]) == 0.0


def test_eval_scores_a_checkpoint_over_evaluation_seeds(sft_run, tmp_path, capsys):
    """--stage eval: each evaluation seed's table (seed 3's is the SFT stage's own, which ran with
    --seed 3, read back from its record), their mean and spread, and one JSON line. On copies of
    the fixture's checkpoint and record: eval adds to the record beside its checkpoint."""
    out, sft = sft_run
    _copy_caches(out, tmp_path, ("sft.pt", "sft.eval.json"))
    ck = str(tmp_path / "sft.pt")
    L.main(["--stage", "eval", "--out", str(tmp_path), "--checkpoint", ck, "--eval-seeds", "4",
            "--eval-episodes", "4", "--device", "cpu", "--ranks", "1"])
    printed = capsys.readouterr().out
    assert "note:" not in printed                              # scored at its own delta
    line = json.loads(printed.strip().splitlines()[-1])
    assert line["stage"] == "eval" and line["eval_seeds"] == [0, 1, 2, 3]
    assert line["seeds"][3] == sft["trained"]
    sr = [m["sr"] for m in line["seeds"]]
    assert line["mean"]["sr"] == pytest.approx(np.mean(sr))
    assert line["std"]["sr"] == pytest.approx(np.std(sr, ddof=1))
    far = [m["bins"][">200"]["spl"] for m in line["seeds"]]
    assert line["mean"]["bins"][">200"]["spl"] == pytest.approx(np.mean(far))
    with open(tmp_path / "sft.eval.json") as f:                # beside the checkpoint
        rec = json.load(f)
    policy = L.load_checkpoint(ck, torch.device("cpu"), "")[0]
    for k in (0, 3):                                            # the episodes, rolled out here
        eps = L.rollout(policy, range(4), [(k, s) for s in range(4)], L.EVAL_STEPS, 0.995)
        assert rec["per_episode"][k]["steps"] == [int(e["steps"]) for e in eps]
    L.main(["--stage", "eval", "--out", str(tmp_path), "--checkpoint", ck, "--eval-seeds", "1",
            "--eval-episodes", "1", "--device", "cpu", "--ranks", "1", "--delta", "0.99"])
    assert "note: --delta 0.99 here; " in capsys.readouterr().out        # trained at 0.995


def _bootstrap_reference(a, b, rng, n):
    """A loop: resample training seeds, then evaluation seeds, then episodes, the same draws for
    both rows, and the 2.5 and 97.5 percentiles of the mean difference."""
    K, S, E = a.shape
    means = []
    for _ in range(n):
        k = rng.integers(K, size=K)
        s = rng.integers(S, size=S)
        e = rng.integers(E, size=E)
        means.append(np.mean([a[i][j][e].mean() - b[i][j][e].mean() for i in k for j in s]))
    return np.percentile(means, [2.5, 97.5])


def test_paired_bootstrap_interval():
    rng = np.random.default_rng(0)
    hard = rng.random((2, 3, 200)) < 0.5                    # what both rows share per episode
    gain = np.array([0.02, 0.25])[:, None, None]            # a's gain differs by training seed
    a = hard | (rng.random(hard.shape) < gain)
    b = hard.copy()
    mean, lo, hi = L.paired_difference(a, b, np.random.default_rng(1), n=4000)
    assert mean == pytest.approx((a.astype(float) - b).mean())
    ref_lo, ref_hi = _bootstrap_reference(a.astype(float), b.astype(float), rng, 2000)
    assert lo == pytest.approx(ref_lo, abs=0.01) and hi == pytest.approx(ref_hi, abs=0.01)
    assert 0 < lo < mean < hi
    assert L.paired_difference(a, a, rng) == (0.0, 0.0, 0.0)
    # paired, the part both rows share cancels: narrower than resampling each row on its own
    a, b = a[:1, :1], b[:1, :1]
    _, lo, hi = L.paired_difference(a, b, rng)
    def resample(x):
        return x[0, 0, rng.integers(200, size=200)].mean()
    unpaired = [resample(a) - resample(b) for _ in range(2000)]
    assert hi - lo < 0.5 * np.diff(np.percentile(unpaired, [2.5, 97.5]))[0]


def _synthetic_record(rng, p, seeds=3, n=60):
    """An evaluation record of n episodes under each evaluation seed, each a success with
    probability p, the oracle horizons spanning the three bins."""
    oracle = [30 + 5 * i for i in range(n)]
    summaries, per_episode = [], []
    for _ in range(seeds):
        success = rng.random(n) < p
        eps = [dict(success=bool(s), spl=0.8 * s, oracle=o) for s, o in zip(success, oracle)]
        summaries.append(L.summarize(eps))
        per_episode.append(dict(success=success.tolist(), spl=(0.8 * success).tolist()))
    mean, std = L.mean_and_std(summaries)
    return dict(seeds=summaries, mean=mean, std=std, per_episode=per_episode, oracle=oracle)


def test_the_table_pairs_the_claims_rows_on_the_training_seeds_both_have():
    """Each claim's difference is a - b over the training seeds both rows have (SFT: the one
    start of every run), seed k against seed k, and beyond 200 steps over the long-horizon set's
    records; a pair's interval is the same whichever other rows exist; a row's figures are the
    mean and the n - 1 spread of its runs' means, and of its runs' value errors those known."""
    rng = np.random.default_rng(0)
    sft, inf = [_synthetic_record(rng, 0.3)], [_synthetic_record(rng, 0.5)]
    s30 = [_synthetic_record(rng, 0.7), _synthetic_record(rng, 0.6)]
    rpp = [_synthetic_record(rng, 0.4), _synthetic_record(rng, 0.45)]
    records = {"SFT": sft, "HAPO (sigma=30)": s30, "HAPO (sigma=inf)": inf,
               "REINFORCE++ (sparse)": rpp}
    long = {k: [_synthetic_record(rng, 0.2 + i / 10, n=40) for _ in v]
            for i, (k, v) in enumerate(records.items())}            # the long-horizon set's

    def summary(seconds, ve_timestep_far, shift):  # an RL run's metrics summary line
        ve = {k: {b: 1.0 + i / 10 + shift for b in ("all", "t<200", "t>=200")}
              for i, k in enumerate(L.KERNELS)}
        ve["timestep"]["t>=200"] = ve_timestep_far
        return dict(stage="rl", seconds=seconds, value_error_by_kernel=ve,
                    return_correlation=dict(timestep=-0.2 - shift, distance=0.1))
    summaries = {"HAPO (sigma=30)": [summary(60, 0.5, 0.0), summary(120, None, 0.2)],
                 "HAPO (sigma=inf)": [None]}                         # a run without its summary
    cfg = L.parse_args([])
    rows, paired, md = L.table_report(records, summaries, cfg, long)
    assert list(paired) == ["HAPO (sigma=30) - SFT", "REINFORCE++ (sparse) - SFT",
                            "HAPO (sigma=inf) - REINFORCE++ (sparse)",
                            "HAPO (sigma=30) - HAPO (sigma=inf)"]     # no per-traj, no distance

    def success(recs):  # (runs, seeds, episodes)
        return np.array([[e["success"] for e in r["per_episode"]] for r in recs], float)
    for name, a, b, n in (("HAPO (sigma=30) - SFT", "HAPO (sigma=30)", "SFT", 2),
                          ("REINFORCE++ (sparse) - SFT", "REINFORCE++ (sparse)", "SFT", 2),
                          ("HAPO (sigma=inf) - REINFORCE++ (sparse)", "HAPO (sigma=inf)",
                           "REINFORCE++ (sparse)", 1),
                          ("HAPO (sigma=30) - HAPO (sigma=inf)", "HAPO (sigma=30)",
                           "HAPO (sigma=inf)", 1)):
        p = paired[name]
        assert p["runs"] == n
        for key, recs in (("sr", records), ("sr_long", long)):
            ours, theirs = recs[a][:n], (recs[b] * n)[:n]
            assert p[key][0] == pytest.approx(100 * (success(ours) - success(theirs)).mean())
        assert p["sr"][1] < p["sr"][0] < p["sr"][2]
        assert p["spl"][0] == pytest.approx(0.8 * p["sr"][0])             # spl = 0.8 x success
    # seed k against seed k: a row against a copy of itself differs by exactly nothing
    same = L.table_report(dict(records, **{"HAPO (sigma=inf)": list(s30)}), {}, cfg, long)[1]
    assert same["HAPO (sigma=30) - HAPO (sigma=inf)"]["sr"] == [0.0, 0.0, 0.0]
    fewer = L.table_report({k: v for k, v in records.items() if "REINFORCE" not in k}, {}, cfg,
                           long)[1]
    assert list(fewer) == ["HAPO (sigma=30) - SFT", "HAPO (sigma=30) - HAPO (sigma=inf)"]
    assert all(fewer[k] == paired[k] for k in fewer)
    means = [100 * success([r]).mean() for r in s30]
    assert rows["HAPO (sigma=30)"]["mean"]["sr"] == pytest.approx(np.mean(means))
    assert rows["HAPO (sigma=30)"]["std"]["sr"] == pytest.approx(np.std(means, ddof=1))
    assert rows["SFT"]["std"] == sft[0]["std"] and rows["SFT"]["runs"] == 1
    far = [100 * success([r]).mean() for r in long["HAPO (sigma=30)"]]
    assert rows["HAPO (sigma=30)"]["long"][0]["sr"] == pytest.approx(np.mean(far))
    unscored = L.table_report(records, {}, cfg, dict(long, SFT=[]))
    assert unscored[0]["SFT"]["long"] is None
    assert unscored[1]["HAPO (sigma=30) - SFT"]["sr_long"] is None
    ve = rows["HAPO (sigma=30)"]["value_error"]
    assert ve["timestep"]["t>=200"] == 0.5 and ve["distance"]["all"] == pytest.approx(1.4)
    assert rows["HAPO (sigma=30)"]["seconds"] == [60, 120]
    assert rows["HAPO (sigma=inf)"]["seconds"] == []
    md = md.splitlines()
    horizon = [x for x in md if x.startswith("| HAPO (sigma=30) | 2 | **")]
    # each figure the mean of its two runs ± their spread, 0.2 / sqrt(2); one run's: no spread
    near = "**1.100** ± 0.141 / 1.200 ± 0.141 / 1.300 ± 0.141 / 1.400 ± 0.141"  # all, t < 200
    far = "1.100 ± 0.141 / 1.200 ± 0.141 / **0.500** / 1.400 ± 0.141"
    assert horizon == [f"| HAPO (sigma=30) | 2 | {near} | {near} | {far} | "
                       "-0.300 ± 0.141 / +0.100 ± 0.000 |"]
    assert "| all steps: sigma=inf / per-traj / sigma=30 / distance, 30 |" in md[-4]
    unknown = " | ".join(["- / - / - / -"] * 3)                    # its run without a summary
    assert md[-1] == f"| HAPO (sigma=inf) | 1 | {unknown} | - / - |"
    assert "| HAPO (sigma=30) | 2 | training seeds | " in "\n".join(md)
    m, sd = rows["HAPO (sigma=30)"]["long"]                          # the long set's cells
    [row] = [x for x in md if x.startswith("| HAPO (sigma=30) | 2 | training seeds | ")]
    assert f"| {m['sr']:.1f} ± {sd['sr']:.1f} / {m['spl']:.1f} ± {sd['spl']:.1f} | " in row
    d = paired["HAPO (sigma=30) - SFT"]["sr_long"]
    [line] = [x for x in md if x.startswith("| HAPO (sigma=30) - SFT | 2 |")]
    assert line.endswith(f"| {d[0]:+.1f} [{d[1]:+.1f}, {d[2]:+.1f}] |")  # the long set's SR


def test_the_long_horizon_set_is_every_held_out_episode_beyond_200_steps_from_its_start(
        tmp_path, monkeypatch):
    """--eval-set long: the first N held-out episodes from LONG_SEEDS up whose oracle horizon is
    beyond 200 steps, none skipped and none of another set (training, the instruction check, the
    standard evaluation); scanned once, then read back; and what --eval-set long rolls out."""
    cfg = L.parse_args(["--stage", "eval", "--out", str(tmp_path), "--eval-episodes", "6",
                        "--eval-set", "long"])
    seeds = L.long_horizon_seeds(cfg)
    assert len(seeds) == 6 and seeds == sorted(seeds) and seeds[0] >= L.LONG_SEEDS
    assert seeds[-1] < L.CHECK_SEEDS < L.TRAIN_SEEDS and L.LONG_SEEDS >= cfg.eval_episodes
    horizon = {s: L.episode(s)[5] for s in range(L.LONG_SEEDS, seeds[-1] + 1)}
    assert seeds == [s for s, h in horizon.items() if h > 200]
    monkeypatch.setattr(L, "my_share", None)                  # read back: nothing scanned
    assert L.long_horizon_seeds(cfg) == seeds
    monkeypatch.undo()
    rolled = []
    monkeypatch.setattr(L, "rollout", lambda policy, s, keys, *a, **k: rolled.append(s) or [])
    L.held_out(None, cfg, "x")
    assert rolled == [seeds]


def test_kernels_stage_scores_each_baseline_on_one_offline_buffer(sft_run, tmp_path, monkeypatch):
    """--stage kernels: the checkpoint's rollouts of training houses in groups, recorded once as one
    buffer, and kernels.md's every row: each reward (dense; sparse, 1 at the last step of a
    success), gamma (0.9, 0.95, 0.99) and baseline (the timestep kernel at sigma 1 to 300, sigma =
    inf: the constant kernel, per-traj: the house's other rollouts, the distance kernel at --sigma
    30), its VE (the mean |G - V|) and R^2 (1 - mean (G - V)^2 / Var G; 0 where G is constant) over
    all episodes, those of oracle horizon to 200 steps and those beyond, recomputed here with
    returns discounted here and the plain leave-one-out regression (loo_regression); the summary's
    R^2 of every row; the pictures. Between the two runs the buffer (read back, not rolled out
    again) is edited so that each part holds episodes and successes: three rollouts made successes
    (a tiny policy has none), three others' horizons beyond 200 steps."""
    out, _ = sft_run
    _copy_caches(out, tmp_path, ("sft.pt",))
    monkeypatch.setattr(L, "BUFFER", 8)
    monkeypatch.setattr(L, "RL_STEPS", 60)
    argv = ["--stage", "kernels", "--out", str(tmp_path), "--device", "cpu", "--ranks", "1"]
    first = L.main(argv)
    [path] = [f for f in os.listdir(tmp_path) if f.startswith("buffer-")]
    buf = json.loads((tmp_path / path).read_text())
    assert len(buf) == 8 and len({b["seed"] for b in buf}) == 2          # 2 houses, 4 rollouts each
    assert all(b["seed"] >= L.TRAIN_SEEDS and len(b["rewards"]) <= 60 for b in buf)
    far = np.isin(np.arange(8), [1, 2, 6])                 # across both houses, one a success
    for i, b in enumerate(buf):
        b["success"] = int(i % 3 == 0)                     # 0, 3 and 6
        b["oracle"] = 300 if far[i] else min(b["oracle"], 200)
    (tmp_path / path).write_text(json.dumps(buf))
    monkeypatch.setattr(L.NavEnv, "reset", None)                       # the buffer is read back
    s = L.main(argv)
    assert s["r2"]["dense 0.9"] == first["r2"]["dense 0.9"]    # the edits touch no dense return
    assert s["rollouts"] == 8 and s["beyond_200"] == 3
    steps = [np.arange(len(b["actions"])) for b in buf]
    baselines = [(f"sigma={x}", steps, gaussian(x)) for x in (1, 3, 10, 30, 100, 300)] + [
        ("sigma=inf", steps, every), ("per-traj", [np.full(len(t), b["seed"]) for t, b in
                                                   zip(steps, buf)], same),
        ("distance, 30", [steps_to_walk(b["dist"]) for b in buf], gaussian(30.0))]
    rewards = {"dense": [np.array(b["rewards"]) for b in buf],
               "sparse": [np.r_[np.zeros(len(t) - 1), b["success"]] for t, b in zip(steps, buf)]}

    def cell(G, V, pick):  # "VE / R^2 in %" of the episodes picked
        g = np.concatenate([x for x, p in zip(G, pick) if p])
        e = g - np.concatenate([x for x, p in zip(V, pick) if p])
        r2 = 1 - np.mean(e ** 2) / g.var() if g.var() > 0 else 0.0
        return f"{np.abs(e).mean():.3f} / {100 * r2:.1f}"
    rows = []
    for reward, R in rewards.items():
        for gamma in (0.9, 0.95, 0.99):
            G = [returns(r, gamma) for r in R]
            for name, F, kernel in baselines:
                V = loo_regression(G, F, kernel)
                cells = [cell(G, V, pick) for pick in (np.ones(8, bool), ~far, far)]
                rows.append(f"| {reward} | {gamma:g} | {name} | " + " | ".join(cells) + " |")
                e, g = np.concatenate(G) - np.concatenate(V), np.concatenate(G)
                assert s["r2"][f"{reward} {gamma:g}"][name] == pytest.approx(
                    1 - np.mean(e ** 2) / g.var(), rel=1e-9, abs=1e-12), rows[-1]
    md = (tmp_path / "kernels.md").read_text().splitlines()
    assert "(3 beyond 200 steps)" in md[0]
    assert [x for x in md if x.startswith(("| dense |", "| sparse |"))] == rows and len(rows) == 54
    for picture in ("heatmap", "fig5"):
        assert _read_png(s[picture])[2].shape[0] > 100


def test_a_run_summary_is_read_only_from_a_whole_rl_metrics_file(tmp_path):
    line = dict(stage="rl", seconds=5.0, value_error_by_kernel={}, return_correlation={})
    for text, expected in ((json.dumps(line), line), (json.dumps(dict(line, stage="sft")), None),
                           (json.dumps({"stage": "rl", "seconds": 5.0}), None), ("[1, 2]", None),
                           ('{"stage": "rl", "sec', None), ("", None)):
        (tmp_path / "x.jsonl").write_text('{"update": 1}\n' + text)
        assert L.run_summary(str(tmp_path / "x")) == expected, text
    assert L.run_summary(str(tmp_path / "absent")) is None


def test_an_evaluation_record_is_read_back_only_for_its_weights_episodes_and_delta(
        tmp_path, monkeypatch):
    """evaluated reads a seed back from stem.eval.json only if the record is of the same weights,
    model dims, episodes and delta; anything else, torn or foreign, is rolled out anew."""
    rolled = []

    def held_out(policy, cfg, label):  # synthetic episodes whose steps name the seed that ran them
        rolled.append(label)
        return [dict(success=i % 2 == 0, spl=0.5, steps=100 * cfg.seed + i, oracle=40 + 90 * i)
                for i in range(cfg.eval_episodes)]
    monkeypatch.setattr(L, "held_out", held_out)
    cfg = L.parse_args(["--eval-episodes", "3", "--eval-seeds", "2"])
    torch.manual_seed(0)
    pol = L.Policy(heads=2)
    stem = str(tmp_path / "x")
    first = L.recorded_eval(pol, stem, cfg)
    assert rolled == ["x 0", "x 1"] and first["per_episode"][1]["steps"] == [100, 101, 102]
    assert first["mean"]["sr"] == pytest.approx(200 / 3)
    record = (tmp_path / "x.eval.json").read_bytes()
    rolled.clear()
    assert L.recorded_eval(pol, stem, cfg) == first and rolled == []       # read back
    again = L.recorded_eval(pol, stem, cfg, [1, 2])                        # only the new seed
    assert rolled == ["x 2"] and again["per_episode"][0] == first["per_episode"][1]
    wider = L.Policy(heads=4)
    wider.load_state_dict(pol.state_dict())                 # the same weights, other attention
    moved = copy.deepcopy(pol)
    with torch.no_grad():
        next(moved.parameters()).add_(1e-3)
    for policy, c in ((pol, dataclasses.replace(cfg, delta=0.99)), (wider, cfg), (moved, cfg),
                      (pol, dataclasses.replace(cfg, eval_episodes=2))):
        (tmp_path / "x.eval.json").write_bytes(record)
        rolled.clear()
        L.recorded_eval(policy, stem, c, [0])
        assert rolled == ["x 0"]
    rec = json.loads(record)
    for bad in (record[:40], b"[1, 2]", json.dumps(dict(rec, oracle=None)).encode(),
                json.dumps(dict(rec, per_episode=rec["per_episode"][:1])).encode()):
        (tmp_path / "x.eval.json").write_bytes(bad)
        rolled.clear()
        assert L.recorded_eval(pol, stem, cfg) == first and rolled == ["x 0", "x 1"]


def test_the_table_resumes_run_by_run(sft_run, tmp_path, monkeypatch, capsys):
    """--stage table: a run whose checkpoint and evaluation exist is not redone, a run cut off
    midway is trained anew, and each row's figures are its runs' evaluations."""
    out, _ = sft_run
    _copy_caches(out, tmp_path, ("sft.pt",))
    monkeypatch.setattr(L, "TABLE_RUNS", (("timestep", "dense"), ("constant", "dense")))
    monkeypatch.setattr(L, "RL_STEPS", 40)                   # short rollouts and
    monkeypatch.setattr(L, "EVAL_STEPS", 40)                 # evaluations: a quick test
    argv = ["--stage", "table", "--out", str(tmp_path), "--episodes", "16", "--eval-episodes", "1",
            "--eval-seeds", "2", "--train-seeds", "1", "--device", "cpu", "--ranks", "1"]
    rolled = []                                              # (checkpoint, evaluation seed)
    real_held_out = L.held_out
    monkeypatch.setattr(L, "held_out", lambda policy, cfg, label: rolled.append(label)
                        or real_held_out(policy, cfg, label))
    first = L.main(argv)
    # every checkpoint under each evaluation seed once: the RL stage's own evaluations (the SFT
    # start's and the run's, under its training seed 0) are the table's, not rolled out again;
    # and each but the untrained policy once on the long-horizon set
    runs = ("rl-timestep-s30", "rl-constant")
    standard = [f"{c} {k}" for c in ("untrained", "sft") + runs for k in (0, 1)]
    assert sorted(rolled) == sorted(standard + [f"{c}.long {k}" for c in ("sft",) + runs
                                                for k in (0, 1)])
    assert list(first["rows"]) == ["No Training", "SFT", "HAPO (sigma=30)", "HAPO (sigma=inf)"]
    with open(tmp_path / "rl-constant.eval.json") as f:
        rec = json.load(f)
    sr = [100 * np.mean(e["success"]) for e in rec["per_episode"]]
    assert first["rows"]["HAPO (sigma=inf)"]["mean"]["sr"] == pytest.approx(np.mean(sr))
    assert list(first["paired"]) == ["HAPO (sigma=30) - SFT", "HAPO (sigma=30) - HAPO (sigma=inf)"]
    table = (tmp_path / "table.md").read_text()
    calls = []
    real = L.stage_rl
    monkeypatch.setattr(L, "stage_rl", lambda cfg, device: calls.append(cfg) or real(cfg, device))
    rolled.clear()
    again = L.main(argv)
    assert calls == rolled == [] and (tmp_path / "table.md").read_text() == table
    assert again["rows"] == first["rows"]
    ck = torch.load(tmp_path / "rl-constant.pt", weights_only=True)
    ck["interrupted"] = True                                 # cut off in its last update
    torch.save(ck, tmp_path / "rl-constant.pt")
    (tmp_path / "rl-constant.eval.json").unlink()
    third = L.main(argv)
    assert [(c.kernel, c.seed) for c in calls] == [("constant", 0)]
    with open(tmp_path / "rl-constant.eval.json") as f:       # trained anew: the same episodes
        assert json.load(f)["per_episode"] == rec["per_episode"]
    figures = [{k: (r["mean"], r["std"]) for k, r in x["rows"].items()} for x in (first, third)]
    assert figures[0] == figures[1]                          # the same seed: the same run
    calls.clear()
    metrics = tmp_path / "rl-timestep-s30.jsonl"
    metrics.write_text("".join(metrics.read_text().splitlines(keepends=True)[:-1]))
    fourth = L.main(argv)                                    # cut off in its final evaluation
    assert [(c.kernel, c.seed) for c in calls] == [("timestep", 0)]
    for label in ("HAPO (sigma=30)", "HAPO (sigma=inf)"):
        ve = [x["rows"][label]["value_error"] for x in (first, fourth)]
        assert ve[0] == ve[1] and ve[0]["timestep"]["all"] > 0
    calls.clear()
    # begun from another sft.pt, trained with another --rl-lr: trained anew, each
    for key, value in (("start", "another"), ("config", dict(ck["config"], rl_lr=0.5))):
        ck = torch.load(tmp_path / "rl-constant.pt", weights_only=True)
        ck[key] = value
        torch.save(ck, tmp_path / "rl-constant.pt")
        L.main(argv)
    assert [(c.kernel, c.seed) for c in calls] == [("constant", 0)] * 2


# ------------------------------------------------------------ checkpoints and the CLI
def test_missing_and_corrupt_checkpoints_are_one_clear_line(tmp_path):
    with pytest.raises(SystemExit, match="no checkpoint at .*python longnav.py --stage sft"):
        L.main(["--stage", "rl", "--out", str(tmp_path), "--device", "cpu", "--ranks", "1"])
    (tmp_path / "sft.pt").write_bytes(b"not a checkpoint at all")
    with pytest.raises(SystemExit, match="not a readable longnav checkpoint"):
        L.main(["--stage", "rl", "--out", str(tmp_path), "--device", "cpu", "--ranks", "1"])
    rl = str(tmp_path / "rl-distance-s30.pt")                 # an RL run's: made by --stage rl
    with pytest.raises(SystemExit, match="no checkpoint at .*rl-distance-s30.pt; make it with: "
                                         "python longnav.py --stage rl --out "):
        L.main(["--stage", "eval", "--out", str(tmp_path), "--checkpoint", rl, "--ranks", "1"])
    mine = str(tmp_path / "best.pt")                          # a name neither stage writes
    with pytest.raises(SystemExit, match=r"no checkpoint at .*best.pt; make it with: python "
                                         r"longnav.py --stage sft or rl \(they write sft.pt"):
        L.main(["--stage", "eval", "--out", str(tmp_path), "--checkpoint", mine, "--ranks", "1"])


def test_more_ranks_than_gpus_is_one_clear_line(tmp_path, monkeypatch):
    """NCCL refuses two ranks on one GPU: with one GPU, --ranks 2 (or torchrun's two local
    processes) ends before any rank starts."""
    monkeypatch.setattr(L, "pick_device", lambda name: torch.device("cuda"))
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 1)
    monkeypatch.setattr(L, "launch", lambda *a, **k: pytest.fail("ranks were started"))
    monkeypatch.setattr(L, "_rank_main", lambda *a: pytest.fail("a rank was started"))
    argv = ["--stage", "rl", "--out", str(tmp_path), "--device", "cuda"]
    with pytest.raises(SystemExit, match="^error: 2 ranks on CUDA need a GPU each; torch sees 1"):
        L.main(argv + ["--ranks", "2"])
    for k, v in dict(WORLD_SIZE="2", RANK="0", LOCAL_WORLD_SIZE="2").items():
        monkeypatch.setenv(k, v)
    with pytest.raises(SystemExit, match="^error: 2 ranks on CUDA need a GPU each"):
        L.main(argv)


def test_a_stage_says_when_its_start_is_not_what_it_expects(capsys):
    """start_notes: a checkpoint an interrupted run left, or one trained at another --delta, is
    one note each, and a whole one at the same delta none."""
    cfg = L.parse_args(["--delta", "0.99"])
    L.start_notes("runs/sft.pt", dict(stage="sft", step=25, config=dict(delta=0.99)), cfg)
    assert capsys.readouterr().out == ""
    L.start_notes("runs/sft.pt", dict(stage="sft", step=7, interrupted=True,
                                      config=dict(delta=0.995)), cfg)
    assert capsys.readouterr().out.splitlines() == [
        "note: runs/sft.pt is from an interrupted run; its weights hold step 7",
        "note: --delta 0.99 here; runs/sft.pt was trained at 0.995",
    ]
    L.start_notes("runs/rl.pt", dict(stage="rl", update=3, interrupted=True,
                                     config=dict(delta=0.99)), cfg)
    assert capsys.readouterr().out.splitlines() == [
        "note: runs/rl.pt is from an interrupted run; its weights hold update 3"]


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--stage", "fly"], "invalid choice"),
        (["--delta", "1.5"], "out of range"),
        (["--no-such-flag"], "unrecognized"),
        (["--sigma", "0"], "out of range"),
        (["--kernel", "gaussian"], "invalid choice"),
        (["--group-size", "6"], "invalid choice"),
        (["--heads", "5"], "divisible"),
        (["--heads", "64"], "even width"),
        (["--strips", "3"], "strips of a multiple of 4"),
        (["--strips", "32"], "strips of a multiple of 4"),
        (["--sigma", "nan"], "finite"),
        (["--sigma", "1e200"], "out of range"),
        (["--lr", "inf"], "finite"),
        (["--stage", "show", "--train-se", "5"], "unrecognized"),  # no note for an abbreviation
        (["--ranks", "2", "--batch", "1"], "needs --batch of at least"),
    ],
)
def test_bad_options_give_a_clear_error(argv, message, capsys):
    with pytest.raises(SystemExit) as e:
        L.parse_args(argv)
    assert e.value.code == 2 and message in capsys.readouterr().err


def test_only_imitation_ranks_are_bounded_by_its_batch(tmp_path, monkeypatch):
    """--batch is imitation's: rl and the other stages split a PPO minibatch among at most 4."""
    started = []
    monkeypatch.setattr(L, "launch", lambda fn, n, *a, **k: started.append(n) or [None])
    monkeypatch.setattr(L, "cores", lambda: 8)
    for stage in ("sft", "rl", "eval"):
        L.main(["--stage", stage, "--out", str(tmp_path), "--batch", "2", "--device", "cpu"])
    assert started == [2, 4, 4]
    L.main(["--stage", "rl", "--out", str(tmp_path), "--batch", "1", "--ranks", "3", "--device",
            "cpu"])
    assert started[-1] == 3


# what each stage reads beyond --stage, --out, --device, --delta and --smoke (the paper's two
# stages' options, the evaluation's, the table's RL runs', whose kernel, reward and seed the table
# sets itself, the kernels' buffer's, and the model bench times where there is no sft.pt); every
# stage but eval, whose seeds are --eval-seeds, reads --seed too
EVERY = {"--stage", "--out", "--device", "--delta", "--smoke"}
MODEL = {"--d-model", "--layers", "--heads", "--strips"}
RL_RUN = {"--episodes", "--sigma", "--gamma", "--group-size", "--rl-lr", "--ppo-epochs",
          "--eval-every", "--eval-episodes", "--ranks"}
READS = {"sft": MODEL | {"--views", "--pretrain-steps", "--demos", "--sft-steps", "--batch",
                         "--lr", "--sampling", "--eval-episodes", "--ranks"},
         "rl": RL_RUN | {"--kernel", "--reward"}, "table": RL_RUN | {"--eval-seeds",
                                                                  "--train-seeds"},
         "eval": {"--eval-seeds", "--eval-set", "--checkpoint", "--eval-episodes", "--ranks"},
         "kernels": {"--checkpoint", "--group-size", "--sigma", "--ranks"}, "show": set(),
         "bench": MODEL}
READS = {stage: reads | ({"--seed"} if stage != "eval" else set())
         for stage, reads in READS.items()}


@pytest.mark.parametrize("stage", sorted(READS))
def test_help_shows_each_stage_the_options_it_reads_and_a_note_names_the_rest(stage, capsys,
                                                                               monkeypatch):
    """--stage X --help lists what X reads, and nothing else; an option X does not read is taken
    with one note naming it (under torchrun, by rank 0 alone); --help lists everything under the
    stages that read it."""
    with pytest.raises(SystemExit):
        L.main(["--stage", stage, "--help"])
    shown = set(re.findall(r"^  (--[a-z-]+)", capsys.readouterr().out, re.M))
    assert shown == EVERY | READS[stage]
    unread = sorted(set().union(*READS.values()) - READS[stage])
    argv = ["--stage", stage] + [x for flag in unread for x in (flag, _value(flag))]
    L.parse_args(argv)
    order = [f"--{f.name.replace('_', '-')}" for f in dataclasses.fields(L.Config)]
    named = ", ".join(sorted(unread, key=order.index))
    assert capsys.readouterr().out == f"note: --stage {stage} does not read {named}\n"
    monkeypatch.setenv("RANK", "1")                           # torchrun's other ranks: silent
    L.parse_args(argv)
    assert capsys.readouterr().out == ""
    monkeypatch.delenv("RANK")
    with pytest.raises(SystemExit):
        L.main(["--help"])
    out = capsys.readouterr().out
    for flag in READS[stage]:  # under a heading that names the stage
        heading = out[:out.index(f"\n  {flag} ")].rsplit("\noptions of ", 1)[1].split(":")[0]
        assert stage in heading.split(", ") or heading == "every stage", (flag, heading)


def _value(flag):
    """A valid value of an option, not its default."""
    return {"--kernel": "constant", "--reward": "sparse", "--sampling": "random",
            "--eval-set": "standard", "--checkpoint": "x.pt", "--group-size": "2",
            "--sigma": "10", "--delta": "0.99", "--heads": "4", "--d-model": "64",
            "--strips": "8", "--ranks": "1", "--batch": "3", "--episodes": "32",
            "--gamma": "0.9"}.get(flag, "2")


def test_the_cli_says_what_sigma_inf_is_and_the_table_what_it_sets(capsys):
    with pytest.raises(SystemExit):
        L.parse_args(["--sigma", "inf"])
    assert "sigma = inf is the constant kernel: --kernel constant" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        L.main(["--stage", "table", "--help"])
    out = " ".join(capsys.readouterr().out.split())
    assert "the table sets each run's --kernel, --reward and --seed" in out
    with pytest.raises(SystemExit):
        L.main(["--stage", "eval", "--help"])
    out = " ".join(capsys.readouterr().out.split())
    assert "else sft.pt); kernels: whose rollouts (sft.pt)" in out and "(default: )" not in out


def test_smoke_sets_a_small_run_that_the_command_line_still_overrides():
    smoke = L.parse_args(["--smoke"])
    assert smoke.out == "runs/smoke" and (smoke.demos, smoke.episodes) == (60, 64)
    mine = L.parse_args(["--smoke", "--demos", "5", "--out", "x"])
    assert (mine.demos, mine.out, mine.episodes) == (5, "x", 64)
    assert L.parse_args([]) == L.Config()                        # without it: the defaults


def test_a_stage_says_when_it_overwrites_a_checkpoint_of_other_options(sft_run, tmp_path, capsys):
    out, _ = sft_run
    path = os.path.join(out, "sft.pt")
    L.overwrite_note(path, L.parse_args(TINY), "sft")
    assert capsys.readouterr().out == ""                      # the same options: nothing to say
    cfg = L.parse_args(TINY + ["--lr", "0.01", "--sigma", "5"])
    assert capsys.readouterr().out == "note: --stage sft does not read --sigma\n"
    L.overwrite_note(path, cfg, "sft")
    line = capsys.readouterr().out                            # sigma: not an option of sft
    assert line.startswith(f"note: {path}") and "--lr 0.002" in line and "sigma" not in line
    assert "(another --out keeps both)" in line
    cfg = L.parse_args(TINY + ["--stage", "rl", "--rl-lr", "0.5"])
    capsys.readouterr()                                       # its note: rl reads no --demos
    L.overwrite_note(path, cfg, "rl")                         # rl needs its sft.pt
    line = capsys.readouterr().out
    keep = "(another --out holding a copy of sft.pt keeps both)\n"
    assert "--rl-lr 0.0001" in line and line.endswith(keep)
    L.overwrite_note(str(tmp_path / "absent.pt"), L.parse_args(TINY), "rl")
    assert capsys.readouterr().out == ""


def test_an_unwritable_run_folder_is_one_clear_line(tmp_path):
    (tmp_path / "file").write_text("a file, not a folder")
    with pytest.raises(SystemExit, match="cannot write to the run folder"):
        L.main(["--stage", "show", "--out", str(tmp_path / "file" / "runs")])


# ------------------------------------------------------------ pictures and the bench
def _read_png(path):
    """Decode an 8-bit RGB PNG whose rows all use filter 0 (what write_png writes): its signature,
    each row's filter byte and its pixels."""
    data = open(path, "rb").read()
    w, h = struct.unpack(">II", data[16:24])
    raw = zlib.decompress(data[data.index(b"IDAT") + 4:data.index(b"IEND") - 8])
    rows = np.frombuffer(raw, np.uint8).reshape(h, 1 + 3 * w)
    return data[:8], rows[:, 0], rows[:, 1:].reshape(h, w, 3)


def test_bench_runs_at_a_tiny_size(sft_run, tmp_path, monkeypatch):
    """--stage bench, made small: every figure is there, and what it says pruning keeps is what
    Eq. (6) written out keeps of the same demonstrations, at each delta."""
    out, _ = sft_run
    _copy_caches(out, tmp_path, ("sft.pt",))                  # the trained policy's features
    monkeypatch.setattr(L, "BENCH_SECONDS", 0.2)
    monkeypatch.setattr(L, "BENCH_TURNS", (5, 10))
    monkeypatch.setattr(L, "BENCH_DEMOS", 3)
    b = L.main(["--stage", "bench", "--out", str(tmp_path), "--device", "cpu"])
    assert set(b["env_steps_per_s"]) == {1, L.ROLLOUT_BATCH}
    assert set(b["kv_step_ms"]) == set(b["nocache_step_ms"]) == {5, 10}
    assert min(*b["env_steps_per_s"].values(), *b["kv_step_ms"].values(),
               *b["nocache_step_ms"].values()) > 0
    kept = b["kept_after_first_frame"]
    policy = L.load_checkpoint(str(tmp_path / "sft.pt"), torch.device("cpu"), "")[0]
    feats = [policy.encode(L.demonstrate(L.TRAIN_SEEDS + k)["frames"]).numpy() for k in range(3)]
    assert set(kept) == {1.0, L.Config().delta, 0.99} and kept[1.0] == 1.0
    for delta in kept:
        masks = [_reference_masks(f, delta)[1:].ravel() for f in feats]
        assert kept[delta] == pytest.approx(np.mean(np.concatenate(masks)))


def _panel_at(img, panel, x):
    """The row where panel stands in img at column x, else None."""
    h, w = panel.shape[:2]
    return next((y for y in range(img.shape[0] - h + 1)
                 if np.array_equal(img[y:y + h, x:x + w], panel)), None)


def test_show_draws_the_house_the_walk_and_the_views(tmp_path):
    """The map: 20 px a metre, y up, the start a black disc, every target ringed white within
    0.25 m of its surface and black out to 0.35 m, a 2 m scale bar; titled, over a legend."""
    s = L.main(["--stage", "show", "--seed", "3", "--out", str(tmp_path), "--device", "cpu"])
    house, _, cat, *_, start, _ = L.episode(3)
    m, v = _read_png(s["map"])[2], _read_png(s["views"])[2]
    W, H = house.size
    panel = L.draw_map(house, L.demonstrate(3)["path"], cat)
    assert panel.shape == (H * 20, W * 20, 3) and m.shape[1] == W * 20      # 20 px per metre
    assert _panel_at(m, panel, 0) > 0                                       # under its titles
    x, y = start[0] * 20, (H - start[1]) * 20                                # y up
    assert np.all(panel[int(y), int(x)] == 0)                                # the start: black
    # the targets' rings, written out: pixel centres by their distance to each box's surface
    ys, xs = (np.mgrid[int(H * 20) - 1:-1:-1, 0:int(W * 20)] + 0.5) / 20       # y up, as drawn
    d = {i: np.hypot(np.maximum(np.abs(xs - o.x) - o.hx, 0), np.maximum(np.abs(ys - o.y) - o.hy, 0))
         for i, o in enumerate(house.objects)}
    body = np.any([d[i] <= 0 for i in d], 0)                                 # under an object
    away = np.hypot(xs - 0.5, ys - 0.5) > 0.3                                # from a one-point walk
    ring = L.draw_map(house, [(0.5, 0.5)], cat)
    targets = [i for i, o in enumerate(house.objects) if o.cat == cat]
    white = np.any([(d[i] > 0) & (d[i] <= 0.25) for i in targets], 0) & ~body & away
    black = np.any([(d[i] > 0.25) & (d[i] <= 0.35) for i in targets], 0) & ~white & ~body & away
    black[-26:] = white[-26:] = False                                        # the scale bar
    assert white.sum() > 100 and np.all(ring[white] == 255) and np.all(ring[black] == 0)
    assert np.all(panel[-12:-8, 10:50] == 0)                                 # 2 m: 40 px
    tiles = min(16, s["steps"])
    assert v.shape == (-(-tiles // 4) * (L.IMG_H * 3 + 4), 4 * (L.IMG_W * 3 + 4), 3)
    assert s["success"] and s["steps"] > 0 and "policy" not in s and s["curves"] is None


def test_show_with_a_checkpoint_draws_the_policys_walk_beside_the_demonstrators(sft_run, tmp_path):
    out, _ = sft_run
    (tmp_path / "sft.pt").write_bytes(open(os.path.join(out, "sft.pt"), "rb").read())
    s = L.main(["--stage", "show", "--seed", "3", "--out", str(tmp_path), "--device", "cpu"])
    house, _, cat, *_ = L.episode(3)
    W, H = house.size
    m = _read_png(s["map"])[2]
    assert m.shape[1] == 2 * W * 20 + 12 and s["policy"].endswith("sft.pt")
    ep = L.rollout(L.load_checkpoint(s["policy"], "cpu", "")[0], [3], [(3, 3)], L.EVAL_STEPS,
                   L.Config().delta, rows=1)[0]
    # the same walk, replayed, on the right map, level with the demonstrator's
    frames, path = L.walk(3, ep["actions"])
    assert s["policy_steps"] == len(ep["actions"]) == len(frames) and len(path) == len(frames) + 1
    right = L.draw_map(house, path, cat)
    demonstrator = L.draw_map(house, L.demonstrate(3)["path"], cat)
    assert _panel_at(m, right, int(W * 20) + 12) == _panel_at(m, demonstrator, 0) > 0
    xe, ye = path[-1]
    assert np.all(right[int((H - ye) * 20), int(xe * 20)] == 255)            # the end: white
    v = _read_png(s["policy_views"])[2]
    assert v.shape[1] == 4 * (L.IMG_W * 3 + 4)


def test_learning_curves_put_the_curve_where_its_data_say(tmp_path):
    """The imitation-loss curve of a metrics file: found in the decoded PNG, each point of its
    50-step means sits inside the plot frame (also found in the picture) where the data put it."""
    assert L.learning_curves(str(tmp_path)) is None                        # no metrics: no picture
    steps = np.arange(1, 501)
    loss = 3 - 2 * steps / 500 + 0.2 * np.sin(steps / 7)
    with open(tmp_path / "sft.jsonl", "w") as f:
        f.writelines(
            json.dumps(dict(step=int(s), loss=float(v))) + "\n" for s, v in zip(steps, loss)
        )
    img = _read_png(L.learning_curves(str(tmp_path)))[2].astype(int)
    black = np.all(img == 0, -1)
    cols, rows = np.flatnonzero(black.sum(0) > img.shape[0] / 2), np.flatnonzero(
        black.sum(1) > img.shape[1] / 2
    )
    (x0, x1), (y0, y1) = (cols.min(), cols.max()), (rows.min(), rows.max())
    mx, my = steps.reshape(10, 50).mean(1), loss.reshape(10, 50).mean(1)
    px = x0 + (mx - mx.min()) / (mx.max() - mx.min()) * (x1 - x0)
    py = y1 - my / my.max() * (y1 - y0)                                   # the y axis from 0
    curve = np.all(img == L.COLOURS[0], -1)
    for x, y in zip(px.round().astype(int), py.round().astype(int)):
        assert curve[y - 1:y + 2, x].any(), (x, y)
    assert curve[:, x0 + 1:x1].sum() > 2 * (x1 - x0)                      # a line, not just points


def test_heat_map_colours_each_cell_by_its_value():
    """White at 0, blue at the largest value, red as far below 0: each cell's colour, found in the
    picture, in the order of the row."""
    img = L.heat_map("t", ["a"], ["x", "y", "z", "w"], [[2.0, 0.0, -2.0, 1.0]], "row", "column")
    img = img.astype(int)
    blue, red, white, half = (255 - np.array([[224, 136, 75], [40, 200, 200], [0, 0, 0],
                                              [112, 68, 37.5]])).astype(int)
    x = [np.flatnonzero(np.all(img == c, -1).any(0)) for c in (blue, red, half)]
    assert all(len(c) > 40 for c in x) and x[0].max() < x[1].min() < x[1].max() < x[2].min()
    rows = np.flatnonzero(np.all(img == blue, -1).any(1))
    cell = img[rows.max(), x[0].max() + 10:x[1].min() - 10]   # the second cell: white (below 0.0)
    assert np.all(cell == white)


def test_png_writer_round_trips(tmp_path):
    img = np.random.default_rng(0).integers(0, 256, (7, 5, 3), dtype=np.uint8)
    path = str(tmp_path / "test.png")                          # never beside the code
    L.write_png(path, img)
    signature, filters, pixels = _read_png(path)
    assert signature == b"\x89PNG\r\n\x1a\n"
    assert np.all(filters == 0) and np.array_equal(pixels, img)
