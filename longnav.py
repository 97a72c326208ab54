#!/usr/bin/env python3
"""longnav: LongNav-R1 (horizon-adaptive multi-turn RL for long-horizon navigation) in one file.

The paper fine-tunes a 2B vision-language model in Habitat. Here every idea is kept and every part
shrunk until it runs on two CPU cores in minutes: a 2.5D pymunk house seen through a raycast camera,
a small vision encoder pretrained on the camera's free labels and then frozen (the VLM's vision
tower), a tiny multi-turn transformer with a KV cache and online token pruning, a length-balanced
imitation warm-up, and HAPO (kernel-regression advantages) with a dual-clip PPO objective.

    python longnav.py --stage sft     # encoder pretraining + imitation warm-up, then held-out SR
    python longnav.py --stage rl      # HAPO fine-tuning of the SFT checkpoint
    python longnav.py --stage eval    # a checkpoint's held-out table over evaluation seeds
    python longnav.py --stage table   # the paper's Table IV: every RL row over training seeds
    python longnav.py --stage show    # pictures: the walks of demonstrator and policy, curves
    python longnav.py --stage kernels # what each kernel's baseline predicts of the returns
    python longnav.py --stage bench   # env steps/s, KV-cache latency, tokens pruning keeps
    torchrun --nproc-per-node 4 longnav.py --stage rl   # the same on 4 GPUs (sft, rl, eval, table
                                        # and kernels start min(cores, 4) ranks, sft at most its
                                        # --batch: --ranks)

Reading guide. The method comes first, in the paper's order; a reader who stops at Appendix A has
read all of it. A line implementing the paper's equation n ends in "# Eq. (n)", the equation
written out in the comment above it or in its function's docstring.
  1. The task (Sec. III-A)          NavEnv: reset, step, the dense reward, success and SPL;
                                    look: a batch of envs' frames in one render; summarize: SR
                                    and SPL by horizon bin
  2. The rollout (Sec. III-B, IV-A) Encoder: x_t = E(v_t) (Eq. 5); Pruner: the mask m_t (Eq. 6);
                                    Policy.conversation: the multi-turn policy plainly (Eq. 2, 7),
                                    the way in; Policy.tokens: the state s_t (Eq. 7); KVCache,
                                    Policy.step: the same logits, cached and batched; sample:
                                    a_t ~ pi (Eq. 1, 8); rollout: all of it, batched;
                                    Policy.forward: the same logits in one teacher-forced pass
  3. HAPO (Sec. III-C, IV-B)        discounted_returns: G (Eq. 3); kernel_features: f and K
                                    (Eq. 9); baseline: the leave-one-out V (Eq. 4); whiten:
                                    A_norm (Eq. 11); hapo_advantages: all of it; beside it the
                                    special cases (REINFORCE++; GRPO, RLOO: baseline(outcome));
                                    auto_sigma: sigma chosen on the buffer (--sigma auto)
  4. Training (Sec. IV-C)           LengthSampler, il_loss, il_step (Eq. 10); ppo_terms, clipcov,
                                    ppo_loss, ppo_update (Eq. 11); stage_sft, rl_update, stage_rl
  Appendix A, the world (Habitat's stand-in): the house, its physics, the occupancy grid and its
    geodesic fields, the camera, the episodes, the demonstrator, the encoder's pretraining.
  Appendix B, the machinery: ranks, caches and checkpoints, metrics and reports, evaluation
    records, the long-horizon set and the table, the kernels on an offline buffer (Sec. V's
    value-error analysis), pictures, the bench, the CLI.
The method reaches the appendices through these names only: episode, Body, render, IMG_H, IMG_W,
pretrain_encoder (A); my_share, gather_ranks, all_cat, sum_ranks, broadcast_weights, apply_grads
(the ranks' shares; the optimiser step, its gradient clipped to norm 1: not in the paper);
make_demos, digest, save_checkpoint, save_interrupted, load_checkpoint, make_command, start_notes,
overwrite_note, run_name (files); Progress, log_metrics, RLMeter, scored, held_out, describe,
instruction_check, report_sft, report_rl (what a run prints).
"""
import argparse
import contextlib
import copy
import dataclasses
import functools
import hashlib
import inspect
import json
import logging
import math
import os
import signal
import struct
import sys
import textwrap
import time
import zlib
from collections import deque
from dataclasses import dataclass, field
from functools import cached_property, lru_cache
from typing import NamedTuple

import numpy as np
import pymunk
import torch
import torch.distributed as tdist
import torch.nn as nn
import torch.nn.functional as F
from torch.distributed.elastic.multiprocessing import SignalException
from torch.distributed.elastic.multiprocessing.errors import ChildFailedError, record

# ============================================================================ config
STAGES = ("show", "bench", "sft", "rl", "eval", "table", "kernels")
KERNELS = ("constant", "trajectory", "timestep", "distance")
GAUSSIAN = ("timestep", "distance")  # the kernels --sigma shapes (Eq. 9)


TRAINERS = ("sft", "rl", "eval", "table", "kernels")  # the stages that start one rank per core


def _opt(default, help, stages=STAGES, choices=None, lo=None, hi=None, parse=None):
    """A Config field: its default, its --help line, the stages that read it, its checks."""
    return field(default=default, metadata=dict(help=help, stages=stages, choices=choices, lo=lo,
                                                hi=hi, parse=parse or type(default)))


def bandwidth(text):
    """--sigma's value: a number of steps, or auto (chosen on the buffer at each update)."""
    if text == "inf":
        raise argparse.ArgumentTypeError("sigma = inf is the constant kernel: --kernel constant")
    return text if text == "auto" else float(text)


SFT, RL = ("sft",), ("rl", "table")  # the stages of imitation's options, and of RL's


@dataclass
class Config:
    """Every option of every stage, each with the stages that read it (--stage X --help)."""
    stage: str = _opt("sft", "what to run", choices=STAGES)
    out: str = _opt("runs", "run folder: demos, checkpoints, metrics, pictures")
    seed: int = _opt(0, "sft: data, weights, draws; rl: draws (weights: sft.pt's); both: the "
                        "evaluation seed; table: the bootstrap (runs take seeds 0..K-1); show: the "
                        "episode", tuple(s for s in STAGES if s != "eval"), lo=0)
    device: str = _opt("auto", "auto (CUDA when present), cpu or cuda",
                       choices=("auto", "cpu", "cuda"))
    delta: float = _opt(0.995, "pruning: a visual token is kept if its max cosine < delta (1: all)",
                        lo=0.0, hi=1.0)
    eval_episodes: int = _opt(200, "held-out evaluation episodes (the paper's ablations use 200)",
                              ("sft", "rl", "eval", "table"), lo=1)
    # perception pretraining: the frozen vision encoder E
    views: int = _opt(40_000, "training-house views E is pretrained on (rounded up to 100s)", SFT,
                      lo=1)
    pretrain_steps: int = _opt(1500, "encoder pretraining steps of 256 views", SFT, lo=1)
    # imitation warm-up (Section IV-C, appendix "SFT")
    demos: int = _opt(1000, "demonstrations generated on training houses", SFT, lo=1)
    sft_steps: int = _opt(6000, "imitation gradient steps", SFT, lo=1)
    batch: int = _opt(4, "trajectories per imitation step (compute-bound: small batches, many "
                         "steps)", SFT, lo=1)
    lr: float = _opt(2e-3, "imitation learning rate (linear decay to 0)", SFT, lo=0.0)
    sampling: str = _opt("uniform", "demonstrations drawn uniformly over lengths 0-400 (the "
                                    "paper's cure for stop bias) or at random", SFT,
                         ("uniform", "random"))
    # HAPO (Sections III-C, IV-B, IV-C, appendix "RL")
    episodes: int = _opt(4000, "RL training rollouts (the paper's budget), in updates of 16", RL,
                         lo=16)
    kernel: str = _opt("timestep", "HAPO's kernel: constant (sigma=inf), trajectory (the other "
                                   "rollouts of the same episode), timestep (steps taken) or "
                                   "distance (steps still to walk: geodesic / 0.25 m)", ("rl",),
                       KERNELS)
    sigma: float | str = _opt(30.0, "the timestep and distance kernels' bandwidth in steps (Eq. "
                                    "9), or auto: each update, the one of 1, 3, 10, 30, 100, 300, "
                                    "inf whose leave-one-out baseline errs least on the buffer; "
                                    "kernels: the distance baseline's", RL + ("kernels",),
                              lo=1e-3, hi=1e6, parse=bandwidth)
    gamma: float = _opt(0.95, "discount of the returns G (Eq. 3)", RL, lo=0.0, hi=1.0)
    group_size: int = _opt(4, "rollouts of each training episode, every row (the trajectory "
                              "kernel's group); it divides 16", RL + ("kernels",),
                           (1, 2, 4, 8, 16))
    reward: str = _opt("dense", "dense: the paper's shaped reward; sparse: 1/0 success "
                                "(REINFORCE++)", ("rl",), ("dense", "sparse"))
    rl_lr: float = _opt(1e-4, "RL learning rate", RL, lo=0.0)
    ppo_epochs: int = _opt(1, "passes over each batch of 16 new trajectories", RL, lo=1)
    eval_every: int = _opt(0, "updates between held-out evaluations (0: before and after)", RL,
                           lo=0)
    eval_seeds: int = _opt(3, "evaluation sampling seeds 0..N-1 per checkpoint", ("eval", "table"),
                           lo=1)
    eval_set: str = _opt("standard", "held-out episodes 0..N-1 (standard) or the first N beyond "
                                     "200 steps from seed 100,000 (long; the table scores both)",
                         ("eval",), ("standard", "long"))
    train_seeds: int = _opt(3, "RL runs per row, training seeds 0..K-1, all from one sft.pt "
                               "(the table sets each run's --kernel, --reward and --seed)",
                            ("table",), lo=1)
    checkpoint: str = _opt("", "eval: the checkpoint (when not given: the newest RL one in --out, "
                               "else sft.pt); kernels: whose rollouts (sft.pt)",
                         ("eval", "kernels"))
    ranks: int = _opt(0, "processes (torch.distributed data parallel): 0 = one per core, at most "
                         "4 (one per GPU on CUDA); 1 = a single process", TRAINERS, lo=0, hi=4)
    # model (defaults sized for a CPU; bench times an untrained one where --out has no sft.pt)
    d_model: int = _opt(64, "transformer width", SFT + ("bench",), lo=8)
    layers: int = _opt(2, "transformer blocks", SFT + ("bench",), lo=1)
    heads: int = _opt(2, "attention heads (CPU flash attention is slow at heads 16 wide)",
                      SFT + ("bench",), lo=1)
    strips: int = _opt(4, "visual tokens a frame: the frame cut into this many column strips",
                       SFT + ("bench",), lo=1)


# ============================================================================ 1. the task
# Sec. III-A, ObjectNav: in an unseen house, STOP near an object of the instruction's category
# within a step budget; the actions and constants are Habitat's defaults (the house: Appendix A).
ACTIONS = ("STOP", "MOVE_FORWARD", "TURN_LEFT", "TURN_RIGHT")
STOP, FORWARD, LEFT, RIGHT = range(4)
STEP_M, TURN_DEG = 0.25, 30                  # a forward step (m), a turn (degrees)
AGENT_R, CAM_H, HFOV_DEG = 0.18, 0.88, 79.0  # the agent's radius, camera height (m), field of view
SUCCESS_M = 1.0                              # success: STOP this near the target (geodesic, m)
EVAL_STEPS, RL_STEPS = 500, 350              # step budgets: evaluation, RL training
SLACK, SPL_BONUS = 0.01, 2.5                 # dense reward: cost per step, final bonus x SPL
CATEGORIES = ("bed", "sofa", "tv_monitor", "plant", "chair", "toilet")  # the paper's six (HM3D)
TRAIN_SEEDS, EVAL_SEEDS, CHECK_SEEDS = 1_000_000, 0, 500_000  # first training, held-out, check seed


class NavEnv:
    """ObjectNav in a pymunk house, gymnasium-style: reset(seed) -> (obs, info); step(action) ->
    (obs, reward, terminated, truncated, info), which is move(action), then look([env]) (a rollout
    moves each row's env, then renders all their frames at once). obs: {"rgb": (IMG_H, IMG_W, 3)
    uint8, "instruction": category index}; info: geodesic "distance" d to the object, "success",
    "spl", "oracle_horizon", "steps". STOP terminates; max_steps truncates. The appendix's reward:
    r_t = -(d_t - d_{t-1}) - 0.01, and 2.5 SPL on the last step, SPL = S l / max(p, l) with p the
    path walked and l the shortest path into the success region (the start's d minus 1 m)."""

    def __init__(self, max_steps=EVAL_STEPS):
        self.max_steps, self.done = max_steps, True

    def reset(self, seed):
        self.house, self.grid, self.category, self.goal, start, self.oracle = episode(seed)
        self.body = Body(self.house)
        self.body.place(*start)
        self.steps, self.path, self.done, self.success = 0, 0.0, False, False  # a new episode
        self.d = float(self.grid.lookup(self.goal, self.body.pos)[0])
        # the shortest path into the success region (Habitat: to a goal view point)
        self.l = self.d - SUCCESS_M
        return look([self])[0], self._info()

    @property
    def sees_target(self):
        """Does the current frame show an object of the target category? (the grounding label)"""
        return any(c == self.category for c, *_ in self.seen)

    def _info(self):
        spl = self.success * self.l / max(self.path, self.l)
        return {"distance": self.d, "success": self.success, "spl": spl,
                "oracle_horizon": self.oracle, "steps": self.steps}

    def step(self, action):
        reward, terminated, truncated, info = self.move(action)
        return look([self])[0], reward, terminated, truncated, info

    def move(self, action):
        """step without the frame: (reward, terminated, truncated, info); look sets self.seen."""
        if self.done:
            raise RuntimeError("step() after the episode ended: call reset() first")
        if not isinstance(action, (int, np.integer)) or not 0 <= action < len(ACTIONS):
            raise ValueError(f"action must be an int in 0..3 {ACTIONS}, got {action!r}")
        before = self.body.pos
        self.body.act(int(action))
        self.path += math.dist(before, self.body.pos)
        d_prev = self.d
        self.d = float(self.grid.lookup(self.goal, self.body.pos)[0])
        if not math.isfinite(self.d):  # squeezed into a gap narrower than a grid cell: no free
            self.d = d_prev            # cell around it, so hold the last distance (no progress)
        self.steps += 1
        terminated = action == STOP
        truncated = not terminated and self.steps >= self.max_steps
        self.success = bool(terminated and self.d <= SUCCESS_M)
        reward = -(self.d - d_prev) - SLACK                 # the paper's appendix: dense shaping
        self.done = terminated or truncated
        info = self._info()
        if self.done:
            reward += SPL_BONUS * info["spl"]                                  # r_T += 2.5 SPL
        return float(reward), terminated, truncated, info


def look(envs):
    """The observations of a batch of envs, their frames in one render."""
    frames, seen, _ = render([e.body.house for e in envs], [e.body.pose for e in envs])
    for e, s in zip(envs, seen):
        e.seen = s
    return [{"rgb": f, "instruction": CATEGORIES.index(e.category)} for e, f in zip(envs, frames)]


BINS = ("<50", "50-200", ">200")  # the paper's oracle-horizon bins


def horizon_bin(h):
    return "<50" if h < 50 else "50-200" if h <= 200 else ">200"


def summarize(episodes):
    """SR and SPL (percent), overall and per oracle-horizon bin, as the paper's multi-turn table."""
    def m(eps):
        n = len(eps)
        sr = 100 * float(np.mean([e["success"] for e in eps])) if n else 0.0
        spl = 100 * float(np.mean([e["spl"] for e in eps])) if n else 0.0
        return dict(sr=sr, spl=spl, episodes=n)
    out = m(episodes)
    out["bins"] = {b: m([e for e in episodes if horizon_bin(e["oracle"]) == b]) for b in BINS}
    return out


# ============================================================================ 2. the rollout
# Sec. IV-A. Each step: the frame v_t through the frozen encoder E (Eq. 5), pruning of its tokens
# against the history (Eq. 6), the state s_t (Eq. 7) fed to the multi-turn policy, whose KV cache
# holds every earlier step (Eq. 2), and a_t sampled from pi (Eq. 8); Policy.conversation, the
# policy's plain form, is the way in. E stands for the VLM's pretrained vision tower, frozen while
# its language model learns to act: pretrained on the camera's free labels (Appendix A) and
# frozen, a frame's features are computed once, for pruning (Eq. 6), the policy and PPO.
FEAT = 64                         # width of one visual feature x_t (per strip)
START = len(ACTIONS)              # the "previous action" token of the first step


class Encoder(nn.Module):
    """E (Eq. 5): a frame (N, H, W, 3) uint8 -> P features (N, P, FEAT), one per column strip.
    Each 4 x 4 pixel patch goes through one small shared layer (a colour detector), the strip's
    patch features are mixed into one vector, and a LayerNorm without weights keeps every feature
    at one scale, so cosine similarities (pruning) and the projector see comparable vectors."""

    def __init__(self, strips=4):
        super().__init__()
        self.strips = strips
        self.pix = nn.Linear(4 * 4 * 3, 32)
        self.patch = nn.Linear(32 * (IMG_H // 4) * (IMG_W // strips // 4), FEAT)

    def forward(self, frames):
        N, P = frames.shape[0], self.strips
        # pixel (row, col) = (4 i + a, (W / P) p + 4 j + b): split rows into (i, a) and columns
        # into (p, j, b), then order (strip p, patch i, j, pixel a, b, rgb): one view, no copy
        # until the permute, and each patch's 48 values become one row of the shared layer
        pix = frames.view(N, IMG_H // 4, 4, P, IMG_W // P // 4, 4, 3)
        pix = pix.permute(0, 3, 1, 4, 2, 5, 6)
        pix = pix.flatten(4).float().div(255).sub(0.5)                    # (N, P, H/4, W/4P, 48)
        x = self.patch(F.gelu(self.pix(pix)).flatten(2))
        return F.layer_norm(x, (FEAT,))                                   # x_t = E(v_t), Eq. (5)


def kept_first(keep):
    """Per row, the order of columns that puts the kept ones first, in their own order (a stable
    sort): how a ragged batch appends only what it keeps (Pruner, Policy.step)."""
    return torch.argsort((~keep).to(torch.int8), dim=1, stable=True)


class Pruner:
    """Online token pruning (Eq. 6) for a batch of rows, each an episode: a visual token is kept
    iff the maximum cosine similarity of its frozen-encoder feature x_t to the kept visual tokens
    of the row's earlier steps is below delta (the first frame is kept whole; delta >= 1 keeps
    all). Where we depart from the paper: Eq. (6) compares x_t with the cached keys k_1..t-1 by
    their raw product; ours, with the kept frozen features by the cosine. A key changes as the
    weights train, a frozen feature does not, so a recorded mask replays exactly in training."""

    def __init__(self, rows, delta, max_steps, strips, device="cpu"):
        self.delta = delta
        self.P = strips
        # room for every step's P tokens: a step writes all P at n.. and keeps the kept ones
        self.hist = torch.zeros(rows, (max_steps + 1) * strips, FEAT, device=device)
        self.n = torch.zeros(rows, dtype=torch.long, device=device)  # kept tokens held per row

    def reset(self, r):
        self.n[r] = 0  # row r starts an episode: no history

    def __call__(self, x, live):
        """x: this step's frozen-encoder features (B, P, FEAT); live: rows still running."""
        feats = F.normalize(x, dim=-1)
        rows = x.shape[0]
        if self.delta >= 1.0:
            return live[:, None].expand(rows, self.P).clone()
        N = int(self.n.max())
        keep = torch.ones(rows, self.P, dtype=torch.bool, device=feats.device)
        if N:
            # m_t = 1(max_j cos(x_t, x_j) < delta); plainly, for row b and its token p:
            #     keep[b, p] = max(cos(x_t[b, p], h) for h in hist[b, :n[b]]) < delta
            # Batched, every row is compared with the widest row's N slots; slots at or past a
            # row's own n (an earlier episode of the row, or last step's dropped tokens) get
            # -2.0, below any cosine, which takes them out of the max
            sim = feats @ self.hist[:, :N].transpose(1, 2)                       # (B, P, N)
            stale = torch.arange(N, device=feats.device) >= self.n[:, None, None]
            sim.masked_fill_(stale, -2.0)
            keep = sim.amax(-1) < self.delta                                      # Eq. (6)
        keep &= live[:, None]
        # append: all P features at n.., the kept ones first, and n advances by the kept count
        # only, so the dropped tail is overwritten next step
        order = kept_first(keep)
        idx = self.n[:, None] + torch.arange(self.P, device=feats.device)
        each = torch.arange(rows, device=feats.device)[:, None]
        self.hist[each, idx] = feats.gather(1, order[..., None].expand_as(feats))
        self.n += keep.sum(1)
        return keep


def prune_masks(trajectories, delta, rows=32):
    """The masks a rollout records for each trajectory's features (T_i, P, FEAT), `rows` at a time
    as the rollout does (similar lengths together: little padding)."""
    out = [None] * len(trajectories)
    order = sorted(range(len(trajectories)), key=lambda i: len(trajectories[i]))
    for idx in (order[s:s + rows] for s in range(0, len(order), rows)):
        T = torch.tensor([len(trajectories[i]) for i in idx])
        x = torch.zeros(len(idx), int(T.max()), *trajectories[idx[0]].shape[1:])
        for r, i in enumerate(idx):
            x[r, :T[r]] = torch.as_tensor(trajectories[i])
        p = Pruner(len(idx), delta, x.shape[1], x.shape[2])
        keep = torch.stack([p(x[:, t], t < T) for t in range(x.shape[1])], 1).numpy()
        for r, i in enumerate(idx):
            out[i] = keep[r, :T[r]]
    return out


class KVCache:
    """The conversation so far (Eq. 2): every layer's keys and values of a batch of rows,
    pre-allocated, row r holding n[r] tokens. A step appends each row's new tokens at n[r]..
    (begin, then insert in each layer), attends to everything before, and advances n by the
    tokens it kept. Keys are stored after RoPE: a score depends only on the difference of two
    tokens' angles, so the history is never rotated again."""

    def __init__(self, layers, rows, max_steps, strips, heads, head_dim, device):
        # a conversation holds at most 1 + max_steps (P + 1) tokens (the instruction, then per
        # step P visual and one action token); every row writes the batch's widest step (up to
        # P + 2 tokens, its own and then padding), so its last write, at a full row's end, needs
        # P + 2 slots beyond
        capacity = 1 + max_steps * (strips + 1) + strips + 2
        self.k = torch.zeros(layers, rows, capacity, heads, head_dim, device=device)
        self.v = torch.zeros_like(self.k)
        self.n = torch.zeros(rows, dtype=torch.long, device=device)

    def reset(self, r):
        self.n[r] = 0  # row r starts an episode: its old slots are never read again

    def begin(self, width):
        """This step writes `width` tokens a row at slots n.. n + width - 1. Returns the mask
        (B, width, L): slot idx sees its row's slots 0..idx, the history and this step's tokens
        before it, never a stale one (an earlier episode's, or padding the next step overwrites).
        Additive, 0 where seen and -inf where not: what attention would make of a boolean mask in
        every layer, made once a step."""
        self.idx = self.n[:, None] + torch.arange(width, device=self.n.device)
        self.end = int(self.idx.max()) + 1  # the last slot written, + 1: what a layer attends to
        seen = torch.arange(self.end, device=self.n.device) <= self.idx[:, :, None]
        return torch.where(seen, 0.0, -math.inf).to(self.k.dtype)

    def insert(self, layer, k, v):
        """Write this step's keys and values (B, width, heads, head_dim) of one layer; return the
        layer's keys and values up to the last slot written."""
        rows = torch.arange(len(self.n), device=k.device)[:, None]
        self.k[layer][rows, self.idx] = k
        self.v[layer][rows, self.idx] = v
        return self.k[layer][:, :self.end], self.v[layer][:, :self.end]

    def advance(self, kept):
        self.n += kept


def rope(x, pos):
    """RoPE over the step index: channel pairs of q and k (B, S, heads, head_dim) turn by angles
    proportional to the step pos (B, S), so a score depends on how many steps apart two tokens
    are, and a step's tokens share one position (our choice, as the temporal index of Qwen2-VL's
    M-RoPE gives a frame one)."""
    hd = x.shape[-1]
    angle = pos[..., None, None].float() / 100 ** (torch.arange(0, hd, 2, device=x.device) / hd)
    x1, x2 = x[..., 0::2], x[..., 1::2]
    c, s = angle.cos(), angle.sin()
    return torch.stack([x1 * c - x2 * s, x1 * s + x2 * c], -1).flatten(-2)


class Block(nn.Module):
    """Pre-LayerNorm transformer block; with a cache, its new keys and values go in first."""

    def __init__(self, d, heads):
        super().__init__()
        self.heads = heads
        self.ln1 = nn.LayerNorm(d)
        self.ln2 = nn.LayerNorm(d)
        self.qkv = nn.Linear(d, 3 * d)
        self.proj = nn.Linear(d, d)
        self.mlp = nn.Sequential(nn.Linear(d, 4 * d), nn.GELU(), nn.Linear(4 * d, d))

    def forward(self, x, pos, mask, cache=None, layer=0):
        B, S, d = x.shape                                          # mask: (B, S, L), None = causal
        q, k, v = self.qkv(self.ln1(x)).view(B, S, 3, self.heads, d // self.heads).unbind(2)
        q, k = rope(q, pos), rope(k, pos)                          # cached keys: stored rotated
        if cache is not None:
            k, v = cache.insert(layer, k, v)
        attn_mask = None if mask is None else mask[:, None]
        y = F.scaled_dot_product_attention(q.transpose(1, 2), k.transpose(1, 2), v.transpose(1, 2),
                                           attn_mask=attn_mask, is_causal=mask is None)
        x = x + self.proj(y.transpose(1, 2).reshape(B, S, d))
        return x + self.mlp(self.ln2(x))


class Policy(nn.Module):
    """A tiny decoder-only VLA. An episode is one conversation (Eq. 2): the instruction token, then
    per step t the kept visual tokens f_t of frame v_t (Eq. 5-7), each a strip's x_t through a
    trainable projector (a VLM's merger), and the token e_{t-1} of the previous action, at which
    pi(. | s_t) is read (Eq. 8). Where we depart from the paper: e_{t-1} also carries the goal, as
    a multi-turn prompt restates it (our small policy, trained from scratch, did not learn to read
    a goal given once); and e_{t-1} follows f_t, where Eq. (2) has a_{t-1} before v_t, so that pi
    is read at a token pruning never drops. Every token has its step index (RoPE) and its slot
    (strip, action or instruction), so removing pruned tokens never changes what the rest mean."""

    def __init__(self, d_model=64, layers=2, heads=2, strips=4):
        super().__init__()
        self.dims = dict(d_model=d_model, layers=layers, heads=heads, strips=strips)
        self.P = strips
        self.slot_act, self.slot_instr = strips, strips + 1  # slots: strips 0..P-1, then e, I
        self.encoder = Encoder(strips).requires_grad_(False)             # E, pretrained and frozen
        self.proj = nn.Sequential(nn.Linear(FEAT, d_model), nn.GELU(),
                                  nn.Linear(d_model, d_model))           # as a VLM's merger
        self.act = nn.Embedding(len(ACTIONS) + 1, d_model)             # D: previous action, START
        self.instr = nn.Embedding(len(CATEGORIES), d_model)
        self.slot = nn.Embedding(strips + 2, d_model)
        self.blocks = nn.ModuleList(Block(d_model, heads) for _ in range(layers))
        self.ln = nn.LayerNorm(d_model)
        self.head = nn.Linear(d_model, len(ACTIONS) + 1)               # + "target in view"
        # Slots start small (GPT's 0.02); the goal and previous action at unit scale: with a 0.02
        # goal embedding the policy never learned to read it (p(STOP) was the same for any goal).
        nn.init.normal_(self.slot.weight, std=0.02)

    @property
    def device(self):
        return self.head.weight.device

    def trainable(self):
        return [p for p in self.parameters() if p.requires_grad]

    @torch.no_grad()
    def encode(self, frames, chunk=4096):
        """x_t = E(v_t) (Eq. 5) for frames (N, H, W, 3) uint8, numpy or torch: (N, P, FEAT)."""
        frames = torch.as_tensor(frames)
        parts = [self.encoder(frames[i:i + chunk].to(self.device))
                 for i in range(0, len(frames), chunk)]
        return torch.cat(parts)

    def tokens(self, feats, prev, t, keep, cat):
        """Tokens of N steps (N, P + 2, d), their validity and step index: [instruction (valid at
        t = 0 only), P visual tokens (valid where kept; only those are projected), previous
        action]. Together with the cache of earlier steps, the state of Eq. (7):
        s_t = {k_1..t-1, v_1..t-1, e_{t-1}, f_t}."""
        N, slots = feats.shape[0], self.slot.weight
        vis = torch.zeros(N, self.P, slots.shape[1], device=slots.device)
        # f_t = m_t x_t: only the kept visual tokens exist
        vis[keep] = self.proj(feats[keep])                                   # Eq. (6)
        instruction = self.instr(cat) + slots[self.slot_instr]
        # e_{t-1} = D(a_{t-1}) (self.act is D), with the goal restated
        e = self.act(prev) + self.instr(cat) + slots[self.slot_act]         # Eq. (5)
        # e_{t-1} goes last: pi(. | s_t) is read at a token pruning never drops, after f_t
        x = torch.cat([instruction[:, None], vis + slots[:self.P], e[:, None]], 1)   # Eq. (7)
        valid = torch.cat([(t == 0)[:, None], keep, torch.ones_like(keep[:, :1])], 1)
        return x, valid, t[:, None].expand(valid.shape)

    def trunk(self, x, pos, mask, cache=None):
        for i, blk in enumerate(self.blocks):
            x = blk(x, pos, mask, cache, i)
        return self.head(self.ln(x))

    def new_cache(self, rows, max_steps):
        d, h = self.dims["d_model"], self.dims["heads"]
        return KVCache(len(self.blocks), rows, max_steps, self.P, h, d // h, self.device)

    @torch.no_grad()
    def conversation(self, feats, keep, actions, cat):
        """The plain form of Eq. (2) and (7), the way in to step: one episode's conversation as a
        growing list of tokens, the instruction, then per step t the kept visual tokens f_t and
        e_{t-1}; pi(. | s_t) from one causal pass over the whole list so far, read at e_{t-1}.
        No cache, no batch, no padding. From an episode's recorded features (T, P, FEAT), masks
        (T, P), actions and goal; returns the logits (T, 4) step computes (the tests prove it)."""
        slot, dev = self.slot.weight, self.device
        goal = self.instr(torch.tensor(cat, device=dev))
        tokens, pos, logits = [goal + slot[self.slot_instr]], [0], []
        for t in range(len(actions)):
            for p in range(self.P):
                if keep[t][p]:  # f_t = m_t x_t: a pruned token is never in the list
                    x = torch.as_tensor(feats[t][p], device=dev)
                    tokens.append(self.proj(x) + slot[p])                           # Eq. (6)
                    pos.append(t)
            prev = torch.tensor(START if t == 0 else int(actions[t - 1]), device=dev)
            tokens.append(self.act(prev) + goal + slot[self.slot_act])              # Eq. (5)
            pos.append(t)
            # s_t: I, then per step f_0 e_START, f_1 e_0, ..., f_t e_{t-1} (t from 0 here)
            s = torch.stack(tokens)[None]                                           # Eq. (7)
            z = self.trunk(s, torch.tensor([pos], device=dev), None)                 # Eq. (2)
            logits.append(z[0, -1, :len(ACTIONS)])
        return torch.stack(logits)

    @torch.no_grad()
    def step(self, cache, feats, prev, t, keep, cat, live):
        """Eq. (2) for a batch of rows, the history read from the cache: pi(. | I, v_1..t-1,
        a_1..t-1, v_t) as the action logits (B, 4), what conversation computes. Only each row's
        new tokens are computed, the earlier steps' keys and values read from the cache. A row
        writes its k new tokens (the instruction at t = 0, its kept f_t, e_{t-1}), then padding
        up to the widest row's; the mask hides the padding, and advance(k) lets the next step
        overwrite it."""
        x, valid, pos = self.tokens(feats, prev, t, keep, cat)                  # Eq. (7)
        valid &= live[:, None]
        k = valid.sum(1)
        order = kept_first(valid)[:, :int(k.max())]  # each row's new tokens, cut to the widest
        x = x.gather(1, order[..., None].expand(-1, -1, x.shape[-1]))
        pos = pos.gather(1, order)
        logits = self.trunk(x, pos, cache.begin(order.shape[1]), cache)          # Eq. (2)
        cache.advance(k)
        # pi(. | s_t) is read at the row's last new token, e_{t-1}, at k - 1 (an idle row, k = 0,
        # reads slot 0, and its value is never used)
        return logits[torch.arange(len(k)), (k - 1).clamp(min=0), :len(ACTIONS)]

    def forward(self, episodes, padded=None):
        """One causal pass over whole recorded episodes (teacher forcing, PPO), from their recorded
        features "feats" and kept-token masks "keep": no KV cache, since the masks fix which tokens
        exist, so the pass computes what the rollout's cached steps computed (the tests prove it).
        Returns per-token action logits (B, L, 4), the mask (B, L) of the action tokens (in step
        order) and the grounding logit (B, L): does the step's frame show the target?"""
        dev = self.device
        T = [len(e["actions"]) for e in episodes]

        def all_steps(k):
            return torch.as_tensor(np.concatenate([e[k] for e in episodes]), device=dev)
        feats = all_steps("feats")
        acts = all_steps("actions")
        keep = all_steps("keep")
        t = torch.as_tensor(np.concatenate([np.arange(n) for n in T]), device=dev)
        prev = acts.roll(1)                                                    # a_{t-1}; START at 0
        prev[t == 0] = START
        cat = torch.as_tensor(np.repeat([e["cat"] for e in episodes], T), device=dev)
        x, valid, pos = self.tokens(feats, prev, t, keep, cat)
        is_act = torch.zeros_like(valid)
        is_act[:, -1] = True                            # e_{t-1}: where a_t is read
        seqs = [(x_[v_], p_[v_], a_[v_]) for x_, p_, a_, v_ in  # each episode's valid tokens
                zip(*(z.split(T) for z in (x, pos, is_act, valid)))]
        L = max(len(x_) for x_, _, _ in seqs)

        def pad(z):  # to L rows, at the end
            return F.pad(z, (0, 0) * (z.dim() - 1) + (0, L - len(z)))
        if padded is None:  # one padded pass keeps a GPU busy
            padded = dev.type == "cuda"
        if padded:
            x_ = torch.stack([pad(s[0]) for s in seqs])
            p_ = torch.stack([pad(s[1]) for s in seqs])
            logits = self.trunk(x_, p_, None)  # padding at the end: causal attention never reads it
        else:  # on a CPU one causal pass per episode: attention costs sum L_i^2, not B max L_i^2
            logits = torch.stack([pad(self.trunk(x_[None], p_[None], None)[0])
                                  for x_, p_, _ in seqs])
        is_act = torch.stack([pad(a_) for _, _, a_ in seqs])
        return logits[..., :len(ACTIONS)], is_act, logits[..., -1]


def sample(p, u):
    """a_t ~ pi_theta(. | s_t) (Eq. 1, 8) for rows of action probabilities p (B, 4), by the inverse
    CDF: the first action whose cumulative probability reaches u ~ U(0, 1), u scaled by the row's
    total (float probabilities need not sum to exactly 1)."""
    return (np.cumsum(p, 1) < u[:, None] * p.sum(1, keepdims=True)).sum(1)     # Eq. (1), (8)


@torch.no_grad()
def rollout(policy, seeds, keys, max_steps, delta, rows=16, record=False, label=None):
    """Batched multi-turn rollout: up to `rows` episodes step together, one forward per step; a
    finished row takes the next seed. Each episode draws from its own generator, seeded by its
    key: its draws never depend on the rows or rank beside it (its logits do, in the last bits).
    Returns one dict per seed: actions, log-probs, rewards, success, SPL, ...; with record, also
    the features and masks that make PPO's one-pass recomputation exact without re-encoding."""
    policy.eval()
    dev = policy.device
    B = min(rows, len(seeds))
    envs = [NavEnv(max_steps) for _ in range(B)]
    cur = [None] * B                 # each row's episode in progress (None: the row is idle)
    out = [None] * len(seeds)
    todo = deque(enumerate(zip(seeds, keys)))
    cache = policy.new_cache(B, max_steps)
    pruner = Pruner(B, delta, max_steps, policy.P, dev)
    frames = np.zeros((B, IMG_H, IMG_W, 3), np.uint8)
    prev, t, cat = (torch.zeros(B, dtype=torch.long, device=dev) for _ in range(3))
    progress = Progress(len(seeds), label, "episodes", per_rank=True) if label else None

    def start(r):
        cur[r] = None
        if todo:
            i, (s, key) = todo.popleft()
            obs, info = envs[r].reset(s)
            cache.reset(r)
            pruner.reset(r)
            t[r], prev[r], cat[r] = 0, START, obs["instruction"]
            frames[r] = obs["rgb"]
            cur[r] = dict(index=i, seed=s, rng=np.random.default_rng(key), cat=obs["instruction"],
                          oracle=info["oracle_horizon"], feats=[], keep=[], actions=[], logp=[],
                          rewards=[], dist=[info["distance"]])
    for r in range(B):
        start(r)
    done = 0
    while any(c is not None for c in cur):
        live = torch.tensor([c is not None for c in cur], device=dev)
        # x_t = E(v_t): the frame's visual features
        x = policy.encode(frames)                                                    # Eq. (5)
        # m_t,p = 1 iff max over the kept history of cos(x_t,p, x_t',p') < delta
        keep = pruner(x, live)                                                       # Eq. (6)
        # pi(a_t | s_<=t): the conversation so far, its earlier turns in the KV cache
        logits = policy.step(cache, x, prev, t, keep, cat, live)                    # Eq. (2)
        logp = F.log_softmax(logits.float(), -1).cpu()
        if record:  # to the host once per step, not once per row
            x, keep = x.cpu().numpy(), keep.cpu().numpy()
        u = np.array([c["rng"].random() if c else 0.0 for c in cur])  # the episode's own draw
        # a_t ~ pi(. | s_t): the first action whose cumulative probability passes u
        a = sample(logp.exp().numpy(), u)                                            # Eq. (8)
        going = []  # the rows whose episodes go on: their next frames, in one render
        for r, c in enumerate(cur):
            if c is None:
                continue
            if record:
                c["feats"].append(x[r])
                c["keep"].append(keep[r])
            rew, term, trunc, info = envs[r].move(int(a[r]))
            c["actions"].append(int(a[r]))
            c["logp"].append(float(logp[r, a[r]]))
            c["rewards"].append(rew)
            c["dist"].append(info["distance"])
            if term or trunc:
                c.update(success=info["success"], spl=info["spl"], steps=info["steps"])
                del c["rng"]
                out[c.pop("index")] = {k: np.array(v) if isinstance(v, list) else v
                                       for k, v in c.items()}
                done += 1
                start(r)
                if progress:
                    sr = 100 * np.mean([o["success"] for o in out if o is not None])
                    progress.update(done, SR=sr)
            else:
                going.append(r)
                prev[r] = int(a[r])
                t[r] = t[r] + 1
        if going:
            frames[going] = [obs["rgb"] for obs in look([envs[r] for r in going])]
    return out


# ============================================================================ 3. HAPO
# Sec. III-C, IV-B: critic-free advantages A = G - V, V a leave-one-out kernel regression of the
# returns over the rollout buffer, whose kernel says which steps are alike.
def discounted_returns(r, gamma):
    """G_t = sum_{t' >= t} gamma^(t'-t) r_t' (Eq. 3), by the recursion G_t = r_t + gamma G_{t+1}.
    r_t' is the reward of step t' (the paper writes r_t inside the sum, meaning the same)."""
    G = np.zeros(len(r))
    acc = 0.0
    for t in range(len(r) - 1, -1, -1):
        acc = r[t] + gamma * acc                                                  # Eq. (3)
        G[t] = acc
    return G


def kernel_features(kernel, sigma, lens, groups=None, dists=None):
    """f(s_t) of every step of trajectories of lengths `lens` as an integer bin, and K tabulated
    over the bins (Eq. 4, 9). Gaussian (Eq. 9): the time step t (`timestep`, the paper's) or the
    steps still to walk, round(d_t / STEP_M) from the geodesic distances `dists` (`distance`);
    `trajectory`: the episode in `groups` (GRPO's group); `constant`: one bin (sigma = inf)."""
    if kernel in GAUSSIAN:
        if kernel == "timestep":
            feat = [np.arange(n) for n in lens]
        elif dists is None:
            raise ValueError("the distance kernel needs each trajectory's distances (dists)")
        else:
            feat = [np.round(np.asarray(d, float)[:n] / STEP_M).astype(int)
                    for d, n in zip(dists, lens)]
        b = np.arange(max(f.max() for f in feat) + 1)
        # Eq. (9)'s kernel K(f, f') = exp(-|f - f'|^2 / (2 sigma^2)), tabulated over the bins
        K = np.exp(-(b[:, None] - b[None]) ** 2 / (2 * sigma ** 2))                 # Eq. (9)
    elif kernel == "trajectory":
        _, gid = np.unique(np.asarray(groups), return_inverse=True)
        K = np.eye(gid.max() + 1)
        feat = [np.full(n, g) for n, g in zip(lens, gid)]
    elif kernel == "constant":
        K = np.ones((1, 1))
        feat = [np.zeros(n, int) for n in lens]
    else:
        raise ValueError(f"unknown kernel {kernel!r}")
    return feat, K


def baseline(G, feat, K, n_new, loo=True, outcome=False):
    """V(s_t^i) (Eq. 4) at every step of the buffer's last n_new trajectories, from their returns G
    and features `feat`, K from kernel_features. The samples: every step (G_t', f(s_t')) or, with
    outcome, one per trajectory (G_0, f(s_0)); loo leaves the trajectory out (j != i). Where no
    other sample weighs (a lone trajectory or group, an underflow) V = 0, as verl's RLOO."""
    xs = [f[:1] for f in feat] if outcome else feat                            # sample features
    ys = [g[:1] for g in G] if outcome else G                                  # sample targets
    # V(s_t^i) = sum_{j != i} sum_t' K(f(s_t^i), f(s_t'^j)) G_t'^j / sum_{j != i} sum_t' K(...);
    # plainly, for step t of trajectory i:
    #     num = den = 0
    #     for j, (x_j, y_j) in enumerate(zip(xs, ys)):
    #         if j != i:
    #             for x, y in zip(x_j, y_j):
    #                 num, den = num + K[feat[i][t], x] * y, den + K[feat[i][t], x]
    #     V = num / den
    # K depends on a sample only through its bin, so the double sum over (j, t') collapses into
    # per-bin totals S[b] = sum of G in bin b and counts N[b]: numerator K[f] @ S, denominator
    # K[f] @ N, for the cost of (steps) x (bins)
    S = np.bincount(np.concatenate(xs), np.concatenate(ys), minlength=len(K))
    N = np.bincount(np.concatenate(xs), minlength=len(K))
    V = []
    for i in range(len(G) - n_new, len(G)):
        S_o, N_o = S, N
        if loo:  # j != i: the others' totals, trajectory i's own samples taken out bin by bin
            N_o = N - np.bincount(xs[i], minlength=len(K))                # exact: counts
            # S exactly 0 where no other sample is left (a float subtraction leaves a residue)
            S_o = np.where(N_o > 0, S - np.bincount(xs[i], ys[i], minlength=len(K)), 0.0)
        Kq = K[feat[i]]                                                               # (T_i, bins)
        num, den = Kq @ S_o, Kq @ N_o
        # far from every other sample den is tiny but accurate (a sum of positive weights over
        # exact counts: nothing cancels); 0 only if no other sample exists or its weight underflows
        V.append(np.where(den > 0, num / np.where(den > 0, den, 1.0), 0.0))           # Eq. (4)
    return V


def whiten(A):
    """Eq. (11)'s A_norm = (A - mean(A | B)) / std(A | B) over the steps of an update's
    ROLLOUT_BATCH new trajectories (this B is neither Eq. (4)'s buffer nor the 1 / B of Eq. (11)'s
    minibatch), REINFORCE++'s global normalisation with verl's unbiased variance. Where we depart
    from the paper: eps inside the root, as verl; its "/ std + eps" would not guard the division."""
    flat = np.concatenate(A)
    var = flat.var(ddof=1) if len(flat) > 1 else 0.0
    return [(a - flat.mean()) / np.sqrt(var + 1e-8) for a in A]                      # Eq. (11)


def hapo_advantages(rewards, groups, n_new, kernel="timestep", sigma=30.0, gamma=0.95, loo=True,
                    dists=None):
    """Horizon-adaptive advantages (Eq. 3, 4, 9, 11) of a buffer's last n_new trajectories, from
    each one's rewards, group (episode) and geodesic distances: (whitened A, G, V), each a list."""
    G = [discounted_returns(np.asarray(r, float), gamma) for r in rewards]         # Eq. (3)
    feat, K = kernel_features(kernel, sigma, [len(g) for g in G], groups, dists)
    V = baseline(G, feat, K, n_new, loo)                                            # Eq. (4)
    G = G[len(G) - n_new:]
    # A_t^i = G_t^i - V(s_t^i)
    A = [g - v for g, v in zip(G, V)]                                               # Eq. (3)
    return whiten(A), G, V


# --sigma auto: the paper tunes sigma offline (Sec. V; --stage kernels) and says it "can be
# extended to automated bandwidth tuning using an online rollout buffer".
SIGMA_GRID = (1.0, 3.0, 10.0, 30.0, 100.0, 300.0, math.inf)


def auto_sigma(rewards, groups, kernel, gamma, dists=None):
    """The grid's sigma whose leave-one-out baseline (Eq. 4) over the whole buffer errs least,
    squared (the first of equals). V_t^i leaves trajectory i out but not its house's other
    rollouts: cross-validation at no extra rollout, optimistic for a narrow sigma. Inf: constant."""
    G = [discounted_returns(np.asarray(r, float), gamma) for r in rewards]          # Eq. (3)
    lens, flat = [len(g) for g in G], np.concatenate(G)

    def error(sigma):
        V = baseline(G, *kernel_features(kernel, sigma, lens, groups, dists), len(G))
        return np.mean((flat - np.concatenate(V)) ** 2)
    return min(SIGMA_GRID, key=error)


# The special cases the tests prove: REINFORCE++ is hapo_advantages with the constant kernel and
# no leave-one-out; GRPO (outcome reward, gamma = 1) scores a trajectory once (outcome=True) with
# the trajectory kernel, no leave-one-out, standardised per group (group_standardise); RLOO, with
# leave-one-out, unnormalised. Neither is a --kernel (trajectory's is per step, LOO, whitened).
def group_standardise(A, groups):
    """GRPO's normalisation: per group, (A - mean) / (std + 1e-6), unbiased std, each trajectory
    once. Unlike verl, a trajectory alone in its group keeps its A, which without leave-one-out
    is 0 (its own baseline: no signal), where verl's GRPO passes the raw score."""
    A = list(A)
    groups = np.asarray(groups)
    for g in np.unique(groups):
        mine = np.flatnonzero(groups == g)
        if len(mine) < 2:
            continue
        # each trajectory once: its steps weigh 1 / |tau_i|
        w = np.concatenate([np.full(len(A[i]), 1 / len(A[i])) for i in mine])
        a = np.concatenate([A[i] for i in mine])
        mean = (w * a).sum() / len(mine)
        std = np.sqrt((w * (a - mean) ** 2).sum() / (len(mine) - 1))
        for i in mine:
            A[i] = (A[i] - mean) / (std + 1e-6)
    return A


# ============================================================================ 4. training
# Sec. IV-C: an imitation warm-up on demonstrations (Eq. 10), then multi-turn RL with HAPO's
# advantages in a dual-clip PPO objective (Eq. 11).
# ---------------------------------------------------------------- imitation (Eq. 10)
CURATED_STEPS = 400  # "uniform" draws lengths 0-400 of the demonstrations (truncated at 500)


class LengthSampler:
    """Which demonstrations go into a batch. "uniform" (appendix, SFT data curation): a length bin
    of 50 steps below CURATED_STEPS uniformly, then a demo inside it, so long searches weigh as
    much as short ones and the policy does not learn to stop at the typical length; longer ones
    (many of them failures at the budget) are never drawn. "random": uniform over all demos."""

    def __init__(self, lengths, mode, rng, width=50):
        self.rng, self.mode, self.n = rng, mode, len(lengths)
        lengths = np.asarray(lengths)
        bins = np.where(lengths < CURATED_STEPS, lengths // width, -1)  # -1: never drawn
        self.bins = [np.flatnonzero(bins == b) for b in np.unique(bins[bins >= 0])]
        if mode == "uniform" and not self.bins:
            sys.exit(f"error: no demonstration is shorter than {CURATED_STEPS} steps to sample by "
                     f"length; use more --demos or --sampling random")

    def __call__(self, k):
        if self.mode == "random":
            return self.rng.integers(self.n, size=k)
        picked = (self.bins[i] for i in self.rng.integers(len(self.bins), size=k))
        return np.array([b[self.rng.integers(len(b))] for b in picked])


# Where we depart from the paper: imitation also predicts whether the frame shows the target (the
# grounding label). The paper's VLM knows a toilet before it sees a house; ours starts from nothing
# and, without the label, learned "stop close to anything" instead of reading its goal.
GROUND_W = 3.0


def attach_features(policy, demos, delta):
    """Each demonstration's frames encoded once by the frozen E (then dropped: imitation needs no
    pixel again), and the kept-token masks a rollout would record for them."""
    lengths = [len(d["frames"]) for d in demos]
    feats = policy.encode(np.concatenate([d.pop("frames") for d in demos])).cpu().numpy()
    for d, f in zip(demos, np.split(feats, np.cumsum(lengths)[:-1])):
        d["feats"] = f
    for d, m in zip(demos, prune_masks([d["feats"] for d in demos], delta)):
        d["keep"] = m
    return demos


def il_loss(logits, targets, is_act):
    """Eq. (10): negative log-likelihood of the demonstrated actions, only at action tokens."""
    # L_IL = -sum_i sum_t log pi_theta(a_t^i | I^i, history): the mean over the batch's action
    # tokens (the sum's scale would change the learning rate with the batch's length)
    return F.cross_entropy(logits[is_act], targets[is_act])                     # Eq. (10)


def grounding_loss(seen, demos):
    """Our addition to Eq. (10): does each action token's frame show the target? (logits `seen`)"""
    sees = np.concatenate([d["sees"] for d in demos])
    sees = torch.as_tensor(sees, dtype=torch.float32, device=seen.device)
    return F.binary_cross_entropy_with_logits(seen, sees)


def il_step(policy, opt, mine, batch_steps):
    """One teacher-forced gradient step on this rank's demonstrations `mine`: one causal pass over
    each whole episode (Eq. 10 plus the grounding label). Returns the loss and the batch's padded
    token slots (B x its longest episode's tokens)."""
    policy.train()
    logits, is_act, seen = policy(mine)
    targets = torch.zeros(is_act.shape, dtype=torch.long, device=policy.device)
    actions = np.concatenate([d["actions"] for d in mine])
    targets[is_act] = torch.as_tensor(actions, device=policy.device)
    loss = il_loss(logits, targets, is_act) + GROUND_W * grounding_loss(seen[is_act], mine)
    # this rank's share of the mean over the whole batch's `batch_steps` action tokens: the ranks'
    # summed gradients are one process's
    loss = loss * sum(len(d["actions"]) for d in mine) / batch_steps
    apply_grads(policy, opt, loss)
    return loss.item(), is_act.shape[0] * is_act.shape[1]


# ---------------------------------------------------------------- the objective (Eq. 11)
CLIP_LOW, CLIP_HIGH = 0.2, 0.28   # the asymmetric clip [1 - eps_l, 1 + eps_h] (appendix "RL")
DUAL_CLIP = 3.0                   # A < 0: loss at most 3 |A| (verl's c; the paper gives no c)
KL_BETA = 1e-3                    # beta of the KL term
COV_RATIO, COV_LB, COV_UB = 2e-4, 1.0, 5.0                            # ClipCov (Cui et al. 2025)
# Eq. (4) and (11) call three sets B (Eq. 10 a fourth, imitation's --batch): the baseline's pool,
# the batch whitened (the appendix's "rollout buffer" of 16) and the minibatch
ROLLOUT_BATCH = 16                # new trajectories per update: the batch whiten normalises over
BUFFER = 256                      # the baseline's pool of trajectories (Eq. 4's buffer B)
PPO_BATCH = 4                     # trajectories per minibatch (Eq. 11's B in 1 / (B |tau_i|))


class StepTerms(NamedTuple):
    """Per step, detached, for ClipCov and logs: A, log pi(a), clipped (1.0) or not, KL, entropy."""
    adv: torch.Tensor
    logp: torch.Tensor
    clipped: torch.Tensor
    kl: torch.Tensor
    entropy: torch.Tensor


def ppo_terms(logits, actions, logp_old, adv, ref_logp):
    """The per-step terms of the HAPO objective (Eq. 11) over a batch's valid steps, as a loss: the
    clipped policy-gradient term pg, the KL term, and the StepTerms. Where we depart from the
    paper: its text writes pi_ref in rho; ours is PPO's ratio to pi_old, the policy that collected
    the rollout, whose clip bounds one update's step (pi_ref enters the KL only)."""
    logp_all = F.log_softmax(logits, -1)
    logp = logp_all.gather(1, actions[:, None])[:, 0]
    # rho_t = pi_theta(a_t | s_t) / pi_old(a_t | s_t), from log-probs (clamped: never inf)
    ratio = torch.exp(torch.clamp(logp - logp_old, -20, 20))
    # -min(rho A, clip(rho, 1 - eps_l, 1 + eps_h) A), the objective's term as a loss to minimise
    l1 = -adv * ratio
    l2 = -adv * torch.clamp(ratio, 1 - CLIP_LOW, 1 + CLIP_HIGH)
    pg = torch.maximum(l1, l2)                                                    # Eq. (11)
    # not in Eq. (11), from the paper's appendix: the dual clip caps a negative advantage's loss
    # at -3 A, so one action the old policy found unlikely cannot dominate the batch
    pg = torch.where(adv < 0, torch.minimum(pg, -DUAL_CLIP * adv), pg)
    # beta D_KL(pi_theta || pi_ref), exact over the four actions (no sampled estimate needed)
    kl = (logp_all.exp() * (logp_all - ref_logp)).sum(-1)                         # Eq. (11)
    p = logp_all.detach()
    entropy = -(p.exp() * p).sum(-1)
    return pg, kl, StepTerms(adv, logp.detach(), (l2 > l1).float(), kl.detach(), entropy)


def clipcov(terms, gen=None, ratio=COV_RATIO):
    """ClipCov (Cui et al. 2025), the paper's entropy mask: of a minibatch's unclipped steps whose
    covariance (A - mean A)(log pi - mean log pi) lies in (lb, ub), max(1, ratio x all its steps)
    (verl's clip_num) drawn at random get no policy gradient, so the entropy does not collapse.
    At this scale that is at most one step a minibatch: int(ratio x steps) is 0 below 5,000
    steps, so max(1, .) is 1, and none where no step is a candidate. Returns those steps (bool)."""
    A, lp, was_clipped = terms.adv, terms.logp, terms.clipped > 0
    chosen = torch.zeros_like(was_clipped)
    if ratio > 0:
        cov = (A - A.mean()) * (lp - lp.mean())
        cand = torch.nonzero(~was_clipped & (cov > COV_LB) & (cov < COV_UB))[:, 0]
        pick = torch.randperm(len(cand), generator=gen)[:max(1, int(ratio * len(A)))]
        chosen[cand[pick]] = True
    return chosen


def ppo_loss(pg, kl, weight, masked):
    """The HAPO objective (Eq. 11) as a loss, from ppo_terms' pg and kl; masked: the steps ClipCov
    chose, which keep only their KL term."""
    # J = E[1/B sum_i 1/|tau_i| sum_t (min(rho A, clip(rho) A) - beta KL)], negated: `weight`
    # holds each step's 1 / (B |tau_i|), B the minibatch's PPO_BATCH trajectories, so the sum is
    # the mean over each trajectory's steps, then over trajectories (a long one counts once)
    return (weight * (pg * ~masked + KL_BETA * kl)).sum()                         # Eq. (11)


def ppo_stats(terms, masked):
    """The minibatch's mean KL and entropy, and the shares of clipped and of ClipCov's steps."""
    return dict(kl=terms.kl.mean().item(), clip_frac=(terms.clipped > 0).float().mean().item(),
                cov_frac=masked.float().mean().item(), entropy=terms.entropy.mean().item())


def ppo_update(policy, ref, opt, trajs, A, order, gen):
    """One pass over recorded trajectories with their advantages A, in minibatches of PPO_BATCH
    taken in `order`, against the fixed reference policy `ref`. Each rank's loss is its part of
    the minibatch's Eq. (11), ClipCov chooses among every rank's steps: the ranks' summed
    gradients are one process's."""
    dev = policy.device
    stats = []

    def all_steps(xs, dtype=torch.float32):  # per-trajectory arrays as one tensor of their steps
        return torch.as_tensor(np.concatenate(xs), dtype=dtype, device=dev)
    policy.train()
    for mb in np.array_split(order, len(order) // PPO_BATCH):
        mine = my_share(list(mb))
        batch = [trajs[i] for i in mine]
        logits, is_act, _ = policy(batch)
        with torch.no_grad():
            ref_logp = F.log_softmax(ref(batch)[0][is_act], -1)
        actions = all_steps([b["actions"] for b in batch], torch.long)
        logp_old = all_steps([b["logp"] for b in batch])
        adv = all_steps([A[i] for i in mine])
        # Eq. (11)'s 1 / (B |tau_i|) for every step of trajectory i, B the whole minibatch's size
        weight = all_steps([np.full(len(b["actions"]), 1 / (len(mb) * len(b["actions"])))
                            for b in batch])
        pg, kl, terms = ppo_terms(logits[is_act], actions, logp_old, adv, ref_logp)
        every, at = all_cat(torch.stack(terms, 1))  # every rank's steps; ours start at `at`
        every = StepTerms(*every.unbind(1))
        masked = clipcov(every, gen)
        loss = ppo_loss(pg, kl, weight, masked[at:at + len(adv)])
        norm = apply_grads(policy, opt, loss)
        stats.append(dict(loss=sum_ranks(loss.item()), grad_norm=float(norm),
                          **ppo_stats(every, masked)))
    return stats


# ---------------------------------------------------------------- the two stages (Sec. IV-C)
def fresh_policy(cfg, device, encoder):
    """The untrained policy of a run, on the frozen encoder: the "No Training" row."""
    torch.manual_seed(cfg.seed)  # after pretraining, which a cache may skip: the same policy
    policy = Policy(cfg.d_model, cfg.layers, cfg.heads, cfg.strips).to(device)
    policy.encoder.load_state_dict(encoder.state_dict())
    return policy


def stage_sft(cfg, device):
    """Sec. IV-C's first stage: the frozen encoder (pretrained, or from its cache), then
    length-balanced imitation (Eq. 10), evaluated on held-out houses before and after."""
    t0 = time.time()
    demos = make_demos(cfg)
    encoder, pretrained = pretrain_encoder(cfg, device)
    policy = fresh_policy(cfg, device, encoder)
    broadcast_weights(policy)                          # every rank starts from rank 0's weights
    start = digest(policy.state_dict())                # recorded: where training began
    demos = attach_features(policy, demos, cfg.delta)
    describe(policy, demos, cfg.delta)
    ck_path = os.path.join(cfg.out, "sft.pt")
    overwrite_note(ck_path, cfg, "sft")
    metrics = os.path.join(cfg.out, "sft.jsonl")
    log_metrics(metrics, None, "w")  # a fresh file
    untrained = scored(policy, os.path.join(cfg.out, "untrained"), cfg)
    opt = torch.optim.AdamW(policy.trainable(), lr=cfg.lr, weight_decay=0.01)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: 1 - s / cfg.sft_steps)  # to 0
    lengths = [len(d["actions"]) for d in demos]
    sampler = LengthSampler(lengths, cfg.sampling, np.random.default_rng(cfg.seed))
    progress = Progress(cfg.sft_steps, "sft", "steps")
    losses = []
    done = 0  # steps whose update the weights hold: what an interrupted checkpoint records
    try:
        for step in range(1, cfg.sft_steps + 1):
            batch = [demos[i] for i in sampler(cfg.batch)]
            mine = my_share(batch, [len(d["actions"]) for d in batch])  # this rank's trajectories
            lr = sched.get_last_lr()[0]
            loss, slots = il_step(policy, opt, mine, sum(len(d["actions"]) for d in batch))
            done = step
            sched.step()
            losses.append(sum_ranks(loss))
            log_metrics(metrics, dict(step=step, loss=losses[-1], tokens=int(sum_ranks(slots)),
                                      lr=lr))
            progress.update(step, loss=np.mean(losses[-20:]))
    except KeyboardInterrupt:
        save_interrupted(ck_path, policy, opt, cfg, "step", done, stage="sft", start=start)
    save_checkpoint(ck_path, policy, opt, cfg, stage="sft", step=done, start=start)
    trained = scored(policy, ck_path[:-3], cfg)
    check = instruction_check(policy, cfg, min(30, cfg.demos))
    return report_sft(cfg, untrained, trained, check, losses, pretrained, t0, ck_path, metrics)


def outcome_rewards(trajectory):
    """The REINFORCE++ row's sparse reward: 1 at the last step of a success, 0 everywhere else."""
    rewards = np.zeros(len(trajectory["actions"]))
    rewards[-1] = float(trajectory["success"])
    return rewards


def training_episodes(rng, group_size):
    """The episode seeds of one update: ROLLOUT_BATCH / group_size fresh training episodes (never a
    held-out house). Where we depart from the paper: it dispatches distinct episodes; every row
    here rolls each out group_size times (the trajectory kernel's group), so that all rows train
    on the same kind of batch and only the kernel differs."""
    ep = TRAIN_SEEDS + 5_000_000 + rng.integers(0, 10 ** 9, ROLLOUT_BATCH // group_size)
    return [int(s) for s in np.repeat(ep, group_size)]


def rl_update(policy, ref, opt, cfg, buffer, u, rng, gen):
    """One HAPO update: ROLLOUT_BATCH new trajectories into the buffer, their advantages against
    the whole buffer (Eq. 3, 4, 9, 11), a PPO pass over them (Eq. 11). Returns the trajectories,
    their estimate (A, G, V), the PPO statistics, the rollout's seconds and the sigma used."""
    t0 = time.time()
    seeds = training_episodes(rng, cfg.group_size)
    mine = my_share(list(range(ROLLOUT_BATCH)))      # this rank's rollouts; then every rank has all
    keys = [(cfg.seed, u, i) for i in mine]
    trajs = rollout(policy, [seeds[i] for i in mine], keys, RL_STEPS, cfg.delta,
                    rows=ROLLOUT_BATCH, record=True)
    trajs = gather_ranks(trajs)
    seconds = time.time() - t0
    for tr in trajs:
        if cfg.reward == "sparse":
            tr["rewards"] = outcome_rewards(tr)
        buffer.append((tr["rewards"], tr["seed"], tr["dist"]))
    rewards, groups, dists = zip(*buffer)
    # the REINFORCE++ row (--kernel constant --reward sparse) takes REINFORCE++'s estimator: the
    # buffer's mean return, the trajectory itself included (no leave-one-out), then the whitening;
    # gamma is the run's (its libraries': 1), the objective every row's (KL in the loss, clips)
    loo = not (cfg.kernel == "constant" and cfg.reward == "sparse")
    auto = cfg.sigma == "auto"  # sigma chosen on the buffer the advantages regress over
    sigma = auto_sigma(rewards, groups, cfg.kernel, cfg.gamma, dists) if auto else cfg.sigma
    est = hapo_advantages(rewards, groups, len(trajs), cfg.kernel, sigma, cfg.gamma, loo, dists)
    A = est[0]  # est = (whitened A, G, V) of the new trajectories
    stats = []
    for _ in range(cfg.ppo_epochs):
        stats += ppo_update(policy, ref, opt, trajs, A, rng.permutation(len(trajs)), gen)
    return trajs, est, stats, seconds, sigma


def stage_rl(cfg, device):
    """Sec. IV-C's second stage: HAPO fine-tuning of the SFT checkpoint against its fixed copy (the
    KL reference), evaluated on held-out houses before and after."""
    torch.manual_seed(cfg.seed)  # nothing below draws from it: seeded so that any draw repeats
    sft_path = os.path.join(cfg.out, "sft.pt")
    policy, ck = load_checkpoint(sft_path, device, make_command(sft_path))
    start_notes(sft_path, ck, cfg)
    ref = copy.deepcopy(policy).eval().requires_grad_(False)                # pi_ref: the SFT policy
    start = digest(policy.state_dict())                # recorded: where training began
    opt = torch.optim.AdamW(policy.trainable(), lr=cfg.rl_lr, weight_decay=0.0)
    name = run_name(cfg)
    ck_path = os.path.join(cfg.out, name + ".pt")
    overwrite_note(ck_path, cfg, "rl")
    metrics = os.path.join(cfg.out, name + ".jsonl")
    log_metrics(metrics, None, "w")  # a fresh file
    t0 = time.time()
    before = scored(policy, os.path.join(cfg.out, "sft"), cfg)
    rng = np.random.default_rng(cfg.seed + 1)         # alike on every rank
    gen = torch.Generator().manual_seed(cfg.seed + 1)
    buffer = deque(maxlen=BUFFER)
    meter = RLMeter(cfg)
    evals = []
    updates = cfg.episodes // ROLLOUT_BATCH
    progress = Progress(updates, "rl", "updates")
    done = 0  # updates the weights hold: what an interrupted checkpoint records
    try:
        for u in range(1, updates + 1):
            t_u = time.time()
            trajs, est, stats, t_roll, sigma = rl_update(policy, ref, opt, cfg, buffer, u, rng, gen)
            done = u
            rec = meter.record(u, buffer, trajs, est, stats, time.time() - t_u, t_roll, sigma)
            log_metrics(metrics, rec)
            progress.update(u, SR=rec["sr"], ret=rec["ret"], loss=rec["loss"], kl=rec["kl"],
                            ent=rec["entropy"])
            if cfg.eval_every and u % cfg.eval_every == 0 and u < updates:
                evals.append(dict(update=u, **summarize(held_out(policy, cfg, f"update {u}"))))
                log_metrics(metrics, dict(eval=evals[-1]))
    except KeyboardInterrupt:
        save_interrupted(ck_path, policy, opt, cfg, "update", done, stage="rl", start=start)
    save_checkpoint(ck_path, policy, opt, cfg, stage="rl", update=done, start=start)
    after = scored(policy, ck_path[:-3], cfg)
    return report_rl(cfg, before, after, meter, evals, done, t0, ck_path, metrics)


# ========================================================================== appendix A: the world
# Habitat's stand-in: the house, its physics, the occupancy grid and geodesic fields, the camera,
# the episodes, the demonstrator and the encoder's pretraining on the camera's free labels.
# ---------------------------------------------------------------- the house
# Our house: a grid of square rooms, double walls (one per room, so each side shows its room's
# colour), a 1 m doorway in the middle of a shared wall.
ROOM_M, WALL_R, WALL_H, DOOR_M = 4.0, 0.05, 2.5, 1.0   # room side, wall radius and height, door
CELL = 0.25                     # the occupancy grid's cells (m)
GRID_SIZES = (3, 4, 5)          # rows and cols each drawn from these
EXTRA_DOOR = 0.25               # chance of a door on an edge outside the spanning tree (loops)
FAR_STARTS, FAR_QUANTILE = 0.5, 0.85  # half the episodes: the farthest category, from 85 %+ of
#                                       its reach
# colour, footprint along x wall-parallel and depth (m), height (m); the last five are distractors
OBJECTS = {
    "bed": ((215, 40, 40), (1.4, 1.0), 0.6), "sofa": ((40, 70, 225), (1.4, 0.6), 0.9),
    "tv_monitor": ((25, 25, 25), (0.9, 0.3), 1.3), "plant": ((30, 210, 60), (0.4, 0.4), 1.2),
    "chair": ((250, 145, 0), (0.5, 0.5), 0.9), "toilet": ((250, 250, 250), (0.45, 0.6), 0.8),
    "table": ((115, 65, 25), (1.0, 0.6), 0.75), "cabinet": ((85, 55, 90), (0.8, 0.4), 1.8),
    "bathtub": ((175, 215, 240), (1.5, 0.7), 0.6), "counter": ((105, 105, 125), (1.2, 0.6), 0.9),
    "shelf": ((150, 95, 55), (1.0, 0.35), 2.0),
}
ROOM_TYPES = {  # wall colour and what usually stands there: the semantic prior a searcher exploits
    "bedroom": ((150, 115, 200),
                {"bed": .9, "tv_monitor": .25, "chair": .3, "plant": .15, "cabinet": .6}),
    "bathroom": ((80, 170, 205), {"toilet": .95, "plant": .15, "bathtub": .7}),
    "living_room": ((205, 115, 85),
                    {"sofa": .9, "tv_monitor": .7, "plant": .5, "chair": .2, "table": .6}),
    "kitchen": ((225, 205, 85), {"chair": .6, "plant": .2, "counter": .9, "table": .4}),
    "dining_room": ((135, 180, 105), {"chair": .9, "plant": .35, "table": .9}),
    "office": ((165, 165, 165),
               {"chair": .8, "tv_monitor": .4, "plant": .25, "sofa": .15, "shelf": .8}),
    "hallway": ((200, 185, 160), {"plant": .35, "shelf": .3}),
}
CHECK_P, CHECK_M, CHECKS = 0.5, 2.5, 2  # the demonstrator may walk up to a non-target object
#                                         this near, twice
STRAY = 0.08  # chance per room of one target-category object regardless of priors (priors help,
#               not decide)
WALLS, OBJS, AGENT = 1, 2, 4  # pymunk collision categories: rays query walls and objects apart


@dataclass(frozen=True)
class Obj:
    cat: str
    x: float
    y: float
    hx: float  # half extents of the axis-aligned box
    hy: float


@dataclass(frozen=True)
class House:
    rows: int
    cols: int
    types: tuple      # room type per room, row-major (room r is at row r // cols, col r % cols)
    doors: tuple      # (room a, room b) pairs
    walls: tuple      # (x0, y0, x1, y1, room) segments of radius WALL_R
    objects: tuple    # Obj

    @property
    def size(self):
        return self.cols * ROOM_M, self.rows * ROOM_M

    @cached_property
    def rays(self):
        """The solids as the camera's rays meet them, exactly pymunk's shapes: each one's straight
        sides as a rectangle (lo, hi and its four corners; a wall, a segment of radius WALL_R, is
        2 WALL_R wide) and the walls' rounded ends as discs; per solid the PALETTE row it paints
        (walls by room type, shaded if they face +-x; objects by category), then -1 for "no
        object". Of the ends, only those no other wall shares (door jambs), each with its wall:
        the rest are room corners, whose outer quarter no ray from inside a room can reach."""
        box, radius = self.boxes
        half = box[:, 2:] + radius[:, None] * (box[:, 2:] == 0)  # widen a segment across itself
        w = np.array([s[:4] for s in self.walls], float).reshape(-1, 4)
        rooms = list(ROOM_TYPES)
        paint = ([2 * rooms.index(self.types[s[4]]) + (s[0] == s[2]) for s in self.walls]
                 + [2 * len(ROOM_TYPES) + list(OBJECTS).index(o.cat) for o in self.objects]
                 + [-1])
        ends = np.concatenate([w[:, :2], w[:, 2:]])
        owner = np.tile(np.arange(len(w)), 2)
        _, where, count = np.unique(ends, axis=0, return_inverse=True, return_counts=True)
        jamb = count[where.ravel()] == 1
        lo = (box[:, :2] - half).T
        hi = (box[:, :2] + half).T
        corners = np.array([[lo[0], hi[0], lo[0], hi[0]],
                            [lo[1], lo[1], hi[1], hi[1]]])  # (2, 4, solids)
        return lo, hi, corners, ends[jamb].T, owner[jamb], np.array(paint)

    @cached_property
    def boxes(self):
        """Every solid as an axis-aligned box (x, y, hx, hy) with a rounding radius: walls are
        axis-aligned segments of radius WALL_R, objects plain boxes. For vectorised distances."""
        w = np.array([s[:4] for s in self.walls], float).reshape(-1, 4)
        walls = np.concatenate([(w[:, :2] + w[:, 2:]) / 2, np.abs(w[:, 2:] - w[:, :2]) / 2], 1)
        objs = np.array([(o.x, o.y, o.hx, o.hy) for o in self.objects], float).reshape(-1, 4)
        radii = np.r_[np.full(len(walls), WALL_R), np.zeros(len(objs))]
        return np.concatenate([walls, objs]), radii

    def room_center(self, r):
        return ((r % self.cols) + 0.5) * ROOM_M, ((r // self.cols) + 0.5) * ROOM_M


def make_house(rng):
    """A random house: a spanning tree of doors over a grid of rooms plus extra doors (loops),
    typed rooms, and furniture against the walls placed with room-type priors."""
    rows = int(rng.choice(GRID_SIZES))
    cols = int(rng.choice(GRID_SIZES))
    n = rows * cols
    edges = ([(r, r + 1) for r in range(n) if r % cols < cols - 1]
             + [(r, r + cols) for r in range(n - cols)])
    parent = list(range(n))

    def root(a):
        while parent[a] != a:
            a = parent[a]
        return a
    doors = []
    for k in rng.permutation(len(edges)):  # random Kruskal: a spanning tree, then a few loops
        a, b = edges[k]
        if root(a) != root(b):
            parent[root(a)] = root(b)
            doors.append((a, b))
        elif rng.random() < EXTRA_DOOR:
            doors.append((a, b))
    base = ["living_room", "kitchen", "bathroom", "bedroom"][:n]
    types = base + list(rng.choice(list(ROOM_TYPES), n - len(base)))
    types = tuple(str(types[k]) for k in rng.permutation(n))

    walls = []
    objects = []
    for r in range(n):
        x0, y0 = (r % cols) * ROOM_M, (r // cols) * ROOM_M
        x1, y1 = x0 + ROOM_M, y0 + ROOM_M
        w = WALL_R
        sides = {  # inset wall line, and the neighbour room sharing it
            "S": ((x0 + w, y0 + w), (x1 - w, y0 + w), r - cols),
            "N": ((x0 + w, y1 - w), (x1 - w, y1 - w), r + cols),
            "W": ((x0 + w, y0 + w), (x0 + w, y1 - w), r - 1),
            "E": ((x1 - w, y0 + w), (x1 - w, y1 - w), r + 1)}
        door_sides = []
        for s, (a, b, nb) in sides.items():
            if (min(r, nb), max(r, nb)) in doors:
                door_sides.append(s)
                m = ((a[0] + b[0]) / 2, (a[1] + b[1]) / 2)
                h = DOOR_M / 2
                ax, ay = (h, 0) if s in "SN" else (0, h)
                walls += [(a[0], a[1], m[0] - ax, m[1] - ay, r),
                          (m[0] + ax, m[1] + ay, b[0], b[1], r)]
            else:
                walls.append((a[0], a[1], b[0], b[1], r))
        wishes = [c for c, p in ROOM_TYPES[types[r]][1].items() if rng.random() < p]
        if rng.random() < STRAY:
            wishes.append(str(rng.choice(CATEGORIES)))
        for cat in wishes:
            o = _place(rng, cat, (x0, y0, x1, y1), door_sides, [o for o in objects])
            if o is not None:
                objects.append(o)
    if not any(o.cat in CATEGORIES for o in objects):  # an episode needs a target
        return make_house(rng)
    return House(rows, cols, types, tuple(doors), tuple(walls), tuple(objects))


def _place(rng, cat, room, door_sides, others):
    """Put a box against a random wall of the room, clear of doorways and other furniture."""
    x0, y0, x1, y1 = room
    lw, ld = OBJECTS[cat][1]
    inner = 2 * WALL_R + 0.02
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    for _ in range(20):
        s = "SNWE"[rng.integers(4)]
        hx, hy = (lw / 2, ld / 2) if s in "SN" else (ld / 2, lw / 2)
        # along the wall: flush into a corner, or at least 0.45 m from the side walls, never a gap
        # the 0.36 m wide agent could wedge itself into
        h, lo, hi = (hx, x0, x1) if s in "SN" else (hy, y0, y1)
        spots = [lo + inner + h, hi - inner - h,
                 rng.uniform(lo + inner + h + 0.45, hi - inner - h - 0.45)]
        u = rng.choice(spots, p=[.2, .2, .6])
        if s in "SN":
            x, y = u, (y0 + inner + hy if s == "S" else y1 - inner - hy)
        else:
            x, y = (x0 + inner + hx if s == "W" else x1 - inner - hx), u
        # keep a 1.6 m x 1.2 m zone in front of every doorway free, and 0.45 m between boxes
        blocked = False
        for d in door_sides:
            dx, dy = {"S": (cx, y0), "N": (cx, y1), "W": (x0, cy), "E": (x1, cy)}[d]
            zx, zy = (0.8, 1.2) if d in "SN" else (1.2, 0.8)
            blocked |= abs(x - dx) < hx + zx and abs(y - dy) < hy + zy
        for o in others:
            blocked |= abs(x - o.x) < hx + o.hx + 0.45 and abs(y - o.y) < hy + o.hy + 0.45
        if not blocked:
            return Obj(cat, float(x), float(y), float(hx), float(hy))
    return None


def surface_distance(points, boxes, radii, reach):
    """For a lattice of points (ny, nx, 2) spaced CELL apart, the distance from each to the nearest
    box surface (boxes (x, y, hx, hy), rounded by radii); exact up to reach, beyond it some points
    hold inf. Each box only touches its own window of the lattice, so a house costs milliseconds."""
    d = np.full(points.shape[:2], np.inf)
    x0, y0 = points[0, 0]
    for (x, y, hx, hy), r in zip(boxes.tolist(), radii.tolist()):
        ex, ey = hx + r + reach, hy + r + reach
        i0, i1 = max(int((x - ex - x0) / CELL), 0), max(int((x + ex - x0) / CELL) + 2, 0)
        j0, j1 = max(int((y - ey - y0) / CELL), 0), max(int((y + ey - y0) / CELL) + 2, 0)
        q = np.maximum(np.abs(points[j0:j1, i0:i1] - (x, y)) - (hx, hy), 0)
        np.minimum(d[j0:j1, i0:i1], np.sqrt((q ** 2).sum(-1)) - r, out=d[j0:j1, i0:i1])
    return d


_OFF = np.stack(np.meshgrid(np.arange(-1, 2), np.arange(-1, 2))).reshape(2, 9)  # 3x3 cell offsets


class Grid:
    """Occupancy grid of the agent's centre (cells of CELL m, free if the agent's disc fits) and
    geodesic distance fields on it (8-connected Dijkstra as a vectorised wavefront). The field is
    exact along the 8 grid directions; elsewhere it overestimates, by at most 1 / cos(22.5 deg) in
    the open and more on a steep approach to a doorway."""
    NEIGH = [(dy, dx, math.hypot(dy, dx) * CELL)
             for dy in (-1, 0, 1) for dx in (-1, 0, 1) if dy or dx]

    def __init__(self, house):
        W, H = house.size
        self.nx, self.ny = int(round(W / CELL)), int(round(H / CELL))
        cx, cy = np.meshgrid((np.arange(self.nx) + 0.5) * CELL, (np.arange(self.ny) + 0.5) * CELL)
        self.centers = np.stack([cx, cy], -1)                        # (ny, nx, 2)
        self.free = surface_distance(self.centers, *house.boxes, AGENT_R) >= AGENT_R
        # a diagonal move passes closest to solids at its midpoint, a cell corner: it must fit there
        corners = np.stack(np.meshgrid(np.arange(self.nx + 1) * CELL,
                                       np.arange(self.ny + 1) * CELL), -1)
        corner_free = surface_distance(corners, *house.boxes, AGENT_R) >= AGENT_R
        f = np.pad(self.free, 1)
        self.steps = []  # per neighbour: its cost where the move is allowed
        for dy, dx, cost in self.NEIGH:
            ok = self.free & f[1 + dy:1 + dy + self.ny, 1 + dx:1 + dx + self.nx]
            if dy and dx:
                ok &= corner_free[(dy > 0):(dy > 0) + self.ny, (dx > 0):(dx > 0) + self.nx]
            self.steps.append((dy, dx, np.where(ok, cost, np.inf)))

    def field(self, seeds):
        """Geodesic distance (m) to the nearest seed; seeds: (..., ny, nx) initial values, inf
        elsewhere. Leading dimensions are independent fields, relaxed together (one numpy op
        each)."""
        # d is a view into the interior of the padded p: writing d writes p, so each sweep's
        # shifted windows of p read the neighbours' latest values, and p's border of inf (never
        # written) stands for "off the grid" without a bounds check
        p = np.full(seeds.shape[:-2] + (self.ny + 2, self.nx + 2), np.inf)
        d = p[..., 1:-1, 1:-1]
        d[...] = np.where(self.free, seeds, np.inf)
        new = d.copy()
        tmp = np.empty_like(d)
        while True:
            for dy, dx, cost in self.steps:
                np.add(p[..., 1 + dy:1 + dy + self.ny, 1 + dx:1 + dx + self.nx], cost, out=tmp)
                np.minimum(new, tmp, out=new)
            if np.array_equal(new, d):
                return new
            d[...] = new

    def field_to(self, pts, reach=0.0):
        """Field seeded at free cells within reach + 1.5 cells of any point, with their distance."""
        pts = np.asarray(pts, float).reshape(-1, 2)
        near = np.sqrt(((self.centers[None] - pts[:, None, None]) ** 2).sum(-1)).min(0)
        return self.field(np.where(near <= reach + 1.5 * CELL, near, np.inf))

    def lookup(self, fld, pts):
        """Continuous geodesic distance at points (N, 2): min over the 3x3 free cells around each
        point of the cell's value plus the straight line to it."""
        pts = np.asarray(pts, float).reshape(-1, 2)
        jx = np.floor(pts[:, :1] / CELL).astype(int) + _OFF[0]
        jy = np.floor(pts[:, 1:] / CELL).astype(int) + _OFF[1]
        inside = (jx >= 0) & (jx < self.nx) & (jy >= 0) & (jy < self.ny)
        jx = np.minimum(np.maximum(jx, 0), self.nx - 1)
        jy = np.minimum(np.maximum(jy, 0), self.ny - 1)
        v = np.where(inside, fld[jy, jx], np.inf)
        return (v + np.sqrt(((self.centers[jy, jx] - pts[:, None]) ** 2).sum(-1))).min(1)


def goal_fields(grid, house, cats):
    """Per category, the geodesic distance through free space to the surface of its nearest object:
    seeds are the free cells touching an instance, seeded with their straight distance to it."""
    box, radius = house.boxes
    n_walls = len(house.walls)
    seeds = []
    for cat in cats:
        mine = np.r_[np.zeros(n_walls, bool), [o.cat == cat for o in house.objects]]
        near = surface_distance(grid.centers, box[mine], radius[mine], AGENT_R + 1.5 * CELL)
        seeds.append(np.where(near <= AGENT_R + 1.5 * CELL, near, np.inf))
    return grid.field(np.stack(seeds))


class Body:
    """The physical agent: a pymunk dynamic disc of radius AGENT_R that slides along walls.

    Setting a dynamic body's velocity once and stepping tunnels through walls, so the velocity is
    set inside ``velocity_func`` on every physics sub-step, after the solver's previous contact
    impulses, and one move is split into sub-steps of 5 cm (under the 0.23 m wall+agent radii).
    Chipmunk integrates positions before velocities, so a move runs SUBSTEPS + 1 steps with the
    velocity zeroed for the last: the agent then travels exactly STEP_M in free space. A contact
    found only after a sub-step overlaps by up to 5 cm; zero-velocity steps follow until the
    solver has pushed the agent out (no overlap deeper than 2 mm)."""
    SUBSTEPS, DT = 5, 0.02

    def __init__(self, house):
        self.space = pymunk.Space()
        self.space.collision_slop, self.space.collision_bias = 1e-3, 1e-30  # mm slop, stiff
        self.house = house  # the world it moves in, as its camera sees it (render)
        for x0, y0, x1, y1, room in house.walls:
            s = pymunk.Segment(self.space.static_body, (x0, y0), (x1, y1), WALL_R)
            s.filter, s.friction = pymunk.ShapeFilter(categories=WALLS), 0.0
            self.space.add(s)
        for o in house.objects:
            v = [(o.x - o.hx, o.y - o.hy), (o.x + o.hx, o.y - o.hy),
                 (o.x + o.hx, o.y + o.hy), (o.x - o.hx, o.y + o.hy)]
            s = pymunk.Poly(self.space.static_body, v)
            s.filter, s.friction = pymunk.ShapeFilter(categories=OBJS), 0.0
            self.space.add(s)
        self.body = pymunk.Body(1.0, float("inf"))  # infinite moment: contacts never spin the agent
        disc = pymunk.Circle(self.body, AGENT_R)
        disc.filter, disc.friction = pymunk.ShapeFilter(categories=AGENT), 0.0
        self._v = pymunk.Vec2d(0, 0)
        self.body.velocity_func = lambda body, gravity, damping, dt: setattr(body, "velocity",
                                                                             self._v)
        self.space.add(self.body, disc)
        self.heading = 0  # in units of TURN_DEG, counter-clockwise from +x: turns stay exact

    @property
    def pos(self):
        return float(self.body.position.x), float(self.body.position.y)

    @property
    def pose(self):
        return *self.pos, self.heading

    def place(self, x, y, heading):
        self.body.position, self.body.velocity = (x, y), (0, 0)
        self.heading = heading % (360 // TURN_DEG)
        self.space.reindex_shapes_for_body(self.body)

    def act(self, a):
        if a == LEFT or a == RIGHT:
            self.heading = (self.heading + (1 if a == LEFT else -1)) % (360 // TURN_DEG)
        elif a == FORWARD:
            th = math.radians(self.heading * TURN_DEG)
            speed = STEP_M / (self.SUBSTEPS * self.DT)
            self._v = pymunk.Vec2d(math.cos(th), math.sin(th)) * speed
            for k in range(self.SUBSTEPS + 1):
                if k == self.SUBSTEPS:
                    self._v = pymunk.Vec2d(0, 0)
                self.space.step(self.DT)
            for _ in range(20):  # a contact found in the last sub-steps: let the solver push out
                if self.depth() < 2 * self.space.collision_slop:  # the solver leaves the slop
                    break
                self.space.step(self.DT)
            self.body.velocity = (0, 0)

    def depth(self):
        """Deepest current overlap of the agent with any solid (m)."""
        deepest = [0.0]

        def overlap(arb):
            deepest.append(max([-p.distance for p in arb.contact_point_set.points] + [0.0]))
        self.body.each_arbiter(overlap)
        return max(deepest)


# ---------------------------------------------------------------- the camera
# 64 rays (one per column) keep the camera cheap; 4:3 as Habitat's 640 x 480, whose 63 deg
# vertical view keeps low furniture in sight at stopping distance
IMG_H, IMG_W = 48, 64
FOCAL = (IMG_W / 2) / math.tan(math.radians(HFOV_DEG) / 2)           # pixels, pinhole camera
COL_ANGLES = np.arctan((IMG_W / 2 - (np.arange(IMG_W) + 0.5)) / FOCAL)  # column 0 looks left
CEILING = np.array([205, 200, 190.0])
FLOOR = np.array([95, 85, 75.0])
_ROWS = np.arange(IMG_H)[:, None] + 0.5
_COS = np.cos(COL_ANGLES)
# the camera's colours: per room type its wall colour, then 0.8 of it for walls facing +-x (a
# shading cue for orientation); then per object category its colour; HEIGHTS alike. A fourth
# channel of 0 makes a pixel one 4-byte word, which render's np.where moves at once
PALETTE = np.array([f * np.array(c + (0,), float) for c, _ in ROOM_TYPES.values()
                    for f in (1.0, 0.8)] + [c + (0,) for c, _, _ in OBJECTS.values()] + [(0,) * 4])
_BACKGROUND = np.pad(np.where(_ROWS < IMG_H / 2, CEILING, FLOOR), ((0, 0), (0, 1)))
_BACKGROUND = _BACKGROUND.astype(np.uint8).view(np.uint32)    # (IMG_H, 1): ceiling, then floor
HEIGHTS = np.array([0.0] * 2 * len(ROOM_TYPES) + [h for _, _, h in OBJECTS.values()] + [0.0])
_HEADINGS = np.radians(np.arange(0, 360, TURN_DEG))
_RAYS = np.stack([np.stack([np.cos(th + COL_ANGLES), np.sin(th + COL_ANGLES)], 1)  # per heading;
                  for th in _HEADINGS])                                   # never axis-parallel
_INV = 1 / _RAYS
_OUTER = COL_ANGLES[[0, -1]]
_EDGES = np.stack([np.stack([np.sin(th + _OUTER), -np.cos(th + _OUTER)], 1) * [[-1], [1]]
                   for th in _HEADINGS])  # outward normals of the outer rays
_BOTH = pymunk.ShapeFilter(mask=WALLS | OBJS)


def shade(z):
    return 1.0 / (1.0 + 0.12 * z)  # distance shading: depth cue for a monocular policy


def render(houses, poses):
    """Raycast 2.5D RGB frames of B views at once, houses (B) and poses (B) of (x, y, heading in
    TURN_DEG steps, as Body.pose): frames (B, IMG_H, IMG_W, 3) uint8; per view what the camera
    sees of objects, a (category, hit point, object index) for each column showing one; per
    column what its ray hit (B, IMG_W, 4): the object category index in OBJECTS (-1: none), the
    wall's room type index, the object's and the wall's perpendicular depth (m; inf: no object),
    the free labels of perception pretraining. One ray per column from the agent's centre,
    against its house's solids (pymunk's shapes as House.rays writes them: the tests check each
    column against pymunk's own segment queries): the nearest wall, and the nearest object if
    nearer, so an object shorter than the wall shows the wall above it (no fish-eye). Batched:
    every view's candidates go into one list, each meets its own view's rays, and a segmented
    min over the list (np.minimum.reduceat) gives each ray its nearest wall and object; one view
    at a time computes the same numbers, only with more calls."""
    B = len(houses)
    x, y, hd = (np.array(v) for v in zip(*poses))
    lo, hi, corners, ends, jamb_of, paint = (np.concatenate(a, -1) for a in
                                             zip(*(h.rays for h in houses)))
    n = np.array([len(h.walls) for h in houses])
    size = np.array([len(h.walls) + len(h.objects) for h in houses])
    of = np.repeat(np.arange(B), size)                        # the view of each solid
    e_of = np.repeat(np.arange(B), [h.rays[3].shape[1] for h in houses])  # ... of each wall end
    # only solids not wholly outside one edge of the field of view (a wedge under 180 deg) are hit
    cx, cy = corners[0] - x[of], corners[1] - y[of]                            # (4, solids)
    nx, ny = _EDGES[hd[of]].T      # (solids, edge, x|y) reversed: each (2 edges, solids)
    beyond = cx[:, None] * nx + cy[:, None] * ny > 0                # (4 corners, 2 edges, solids)
    near = np.flatnonzero(~beyond.all(0).any(0))            # not all 4 corners beyond one edge
    near_of = of[near]
    ix, iy = _INV[hd[near_of], :, 0], _INV[hd[near_of], :, 1]                 # (near, W)
    # rectangles, by slabs: a ray enters a box where it has entered both its x and its y extent
    ax, bx = (lo[0, near] - x[near_of])[:, None] * ix, (hi[0, near] - x[near_of])[:, None] * ix
    ay, by = (lo[1, near] - y[near_of])[:, None] * iy, (hi[1, near] - y[near_of])[:, None] * iy
    t_in = np.maximum(np.minimum(ax, bx), np.minimum(ay, by))
    t_out = np.minimum(np.maximum(ax, bx), np.maximum(ay, by))
    box_t = np.where((t_out >= t_in) & (t_out > 0), np.maximum(t_in, 0), np.inf)
    # the walls' rounded ends: discs of radius WALL_R, the nearer of a ray's two crossings
    ex, ey = ends[0] - x[e_of], ends[1] - y[e_of]
    nx, ny = _EDGES[hd[e_of]].T
    jambs = np.flatnonzero((ex * nx + ey * ny < WALL_R).all(0))                # discs within reach
    ex, ey = ex[jambs][:, None], ey[jambs][:, None]
    d = _RAYS[hd[e_of[jambs]]]                                                # (jambs, W, 2)
    b = d[..., 0] * ex + d[..., 1] * ey
    q = b * b - (ex * ex + ey * ey - WALL_R ** 2)
    disc_t = np.where((q >= 0) & (b >= 0), b - np.sqrt(np.abs(q)), np.inf)
    # the list, per view: groups 0 near walls, 1 jambs (each as its wall), 2 near objects, 3 "no
    # object" (the house's last paint row, -1), which keeps a view's objects never empty for
    # reduceat (a view in a closed house always has a wall in sight). lexsort orders by view (its
    # last key leads), then group, and is stable: each group keeps its order, so ties go as argmin
    # breaks them one view at a time. Segments: 2 view (walls, jambs), 2 view + 1 (objects, none)
    solid = near - (np.cumsum(size) - size)[near_of]               # the index in its own house
    view = np.concatenate([near_of, e_of[jambs], np.arange(B)])
    group = np.concatenate([np.where(solid < n[near_of], 0, 2), np.ones(len(jambs)), [3] * B])
    order = np.lexsort((group, view))
    t = np.concatenate([box_t, disc_t, np.full((B, IMG_W), np.inf)])[order]
    ident = np.concatenate([solid, jamb_of[jambs], size])[order]
    seg = 2 * view[order] + (group[order] > 1)
    starts = np.searchsorted(seg, np.arange(2 * B))
    near_t = np.minimum.reduceat(t, starts)                                    # (2 B, W)
    # each ray's first candidate at the minimum, as argmin would pick it in one view's list
    at = np.where(t == near_t[seg], np.arange(len(t))[:, None], len(t))
    hit = ident[np.minimum.reduceat(at, starts)]
    # each house's paint rows start after the earlier houses' solids and their -1 rows
    hit_paint = paint[np.repeat(np.cumsum(size + 1) - size - 1, 2)[:, None] + hit]
    wall_d, obj_d, wall_c = near_t[0::2], near_t[1::2], hit_paint[0::2]
    obj_c = np.where(obj_d < wall_d, hit_paint[1::2], -1)       # -1: PALETTE's and HEIGHTS' last
    hit_x = x[:, None] + obj_d * _RAYS[hd, :, 0]
    hit_y = y[:, None] + obj_d * _RAYS[hd, :, 1]
    seen = []
    for v, h in enumerate(houses):
        c = np.nonzero(obj_c[v] >= 0)[0]
        idx = (hit[2 * v + 1, c] - n[v]).tolist()
        seen.append(list(zip([h.objects[i].cat for i in idx], hit_x[v, c].tolist(),
                             hit_y[v, c].tolist(), idx)))
    wall_z = np.maximum(wall_d * _COS, 1e-3)                                  # perpendicular depth
    obj_z = np.where(obj_c >= 0, obj_d, np.inf) * _COS
    # then each column's wall, then its object's slice; a pixel is one 4-byte word (r, g, b, 0)
    img = _BACKGROUND  # viewed in place as uint32 and back, so byte order never matters
    for z, h, c in ((wall_z, WALL_H, wall_c), (obj_z, HEIGHTS[obj_c], obj_c)):
        top = IMG_H / 2 - FOCAL * (h - CAM_H) / z
        bot = IMG_H / 2 + FOCAL * CAM_H / z
        colour = (PALETTE[c] * shade(z)[..., None]).astype(np.uint8).view(np.uint32)[..., 0]
        img = np.where((_ROWS >= top[:, None]) & (_ROWS < bot[:, None]), colour[:, None], img)
    obj_c = np.where(obj_c >= 0, obj_c - 2 * len(ROOM_TYPES), -1)  # from paint rows to OBJECTS
    labels = np.stack([obj_c, wall_c // 2, obj_z, wall_z], -1)
    img = img.view(np.uint8).reshape(B, IMG_H, IMG_W, 4)
    return np.stack([img[..., k] for k in range(3)], -1), seen, labels  # faster than [..., :3]


# ---------------------------------------------------------------- episodes, the demonstrator
@lru_cache(maxsize=256)
def episode(seed):
    """Everything static about an episode seed: the house, its grid, the target category, the goal
    field, the start pose and the oracle horizon. Cached: RL rolls out each episode group_size
    times, and every evaluation rolls out the same 200 held-out episodes."""
    rng = np.random.default_rng(seed)
    house = make_house(rng)
    grid = Grid(house)
    cats = sorted({o.cat for o in house.objects if o.cat in CATEGORIES})
    far = rng.random() < FAR_STARTS  # long horizons by design: the farthest target, far away
    if not far:                      # else any category, and only its field is needed
        cats = [cats[int(rng.integers(len(cats)))]]
    goals = goal_fields(grid, house, cats)
    reach = np.where(np.isfinite(goals), goals, 0).max(axis=(1, 2))
    k = int(np.argmax(reach))
    cat = cats[k]
    goal = goals[k]
    ok = np.argwhere(np.isfinite(goal) & (goal > SUCCESS_M + 0.5))
    if far:
        ok = ok[goal[tuple(ok.T)] >= FAR_QUANTILE * reach[k]]
    iy, ix = ok[rng.integers(len(ok))]
    start = (float((ix + 0.5) * CELL), float((iy + 0.5) * CELL), int(rng.integers(360 // TURN_DEG)))
    body = Body(house)
    body.place(*start)
    steps = 0
    while steps < 4 * EVAL_STEPS:  # oracle horizon: 2 x the steps of a shortest-path follower
        steps += 1
        a = greedy_action(body, grid, goal, SUCCESS_M - 0.25)
        if a == STOP:
            break
        body.act(a)
    return house, grid, cat, goal, start, 2 * steps


def greedy_action(body, grid, fld, stop_within):
    """One step down a geodesic field: FORWARD if facing the best of the 12 headings (the one whose
    0.25 m step lands on the lowest value, among steps the agent's disc sweeps freely), else turn
    towards it; STOP inside the radius, or inside the success radius when no step gets closer."""
    x, y = body.pos
    here = grid.lookup(fld, (x, y))[0]
    n = 360 // TURN_DEG
    th = np.radians(np.arange(n) * TURN_DEG)
    pts = np.stack([x + STEP_M * np.cos(th), y + STEP_M * np.sin(th)], 1)
    query = body.space.segment_query_first
    fits = [query((x, y), p, AGENT_R - 0.01, _BOTH) is None for p in pts.tolist()]
    v = np.where(fits, grid.lookup(fld, pts), np.inf)  # a swept disc: the physics says if it fits
    if here <= stop_within or (here < SUCCESS_M - 0.1 and v.min() >= here):
        return STOP
    turns = np.minimum((np.arange(n) - body.heading) % n, (body.heading - np.arange(n)) % n)
    h = int(np.argmin(v + 0.02 * turns))  # prefer fewer turns among near-equal steps
    if h == body.heading:
        return FORWARD
    return LEFT if (h - body.heading) % n <= n // 2 else RIGHT


class Demonstrator:
    """A searching demonstrator, our stand-in for the paper's human demonstrations.

    It knows the floor plan (rooms, their types, the occupancy grid) but not where objects are. It
    visits rooms by the room-type prior for the target first and nearest next, scans on entering
    (the paper's "panoramic scanning"), and only once its own camera shows the target does it plan
    a path, to the surface points it saw, and STOP inside the success region, looking at it (it
    turns towards what it saw first, as a person calling STOP would). Now and then it walks up to
    another object it sees, then turns away: without such visits "close to an object" alone would
    predict every STOP in the data, and a policy would learn to stop beside anything. Randomness:
    room choice noise, scan lengths and directions, occasional random turns, which objects it
    checks, the stopping distance."""

    def __init__(self, env, rng):
        self.env, self.rng = env, rng
        self.prior = [ROOM_TYPES[t][1].get(env.category, 0.0) for t in env.house.types]
        # the search: rooms visited, the room it heads for and the field there, the scan
        self.visited, self.room, self.room_field = set(), None, None
        self.scan, self.scan_dir = 0, LEFT
        # the target: instances and surface points seen, the field to them, how close to stop
        self.seen_ids, self.points, self.target = set(), [], None
        self.stop_within = rng.uniform(0.35, 0.85)
        self.face_turns = 0
        self.last = None        # its position before a FORWARD (unchanged: it bumped into a solid)
        # close looks at other objects: those checked, the field to one, its steps, how many
        self.checked, self.detour, self.detour_steps, self.checks = set(), None, 0, 0

    def act(self):
        env, rng = self.env, self.rng
        new = [(x, y) for c, x, y, i in env.seen if c == env.category and i not in self.seen_ids]
        if new:  # the target is in view: plan to the surface points actually seen
            self.seen_ids |= {i for c, x, y, i in env.seen if c == env.category}
            self.points += new
            self.target = env.grid.field_to(self.points, reach=AGENT_R)
        near = {i for c, x, y, i in env.seen
                if c != env.category and math.dist((x, y), env.body.pos) < CHECK_M}
        if self.target is None and self.detour is None and near - self.checked:
            i = int(rng.choice(sorted(near - self.checked)))
            self.checked |= near
            if self.checks < CHECKS and rng.random() < CHECK_P:  # go and look: close, no STOP
                seen_i = [(x, y) for c, x, y, j in env.seen if j == i]
                self.detour = env.grid.field_to(seen_i, reach=AGENT_R)
                self.detour_steps = 0
                self.checks += 1
        if self.last == env.body.pos or (self.target is None and rng.random() < 0.04):
            self.last = None  # bumped into something (or a little noise while searching): turn
            return int(rng.choice([LEFT, RIGHT]))
        if self.target is None and self.detour is not None:
            self.detour_steps += 1
            a = greedy_action(env.body, env.grid, self.detour, self.stop_within)
            if a != STOP and self.detour_steps < 40:
                self.last = env.body.pos if a == FORWARD else None
                return a
            self.detour = None
            self.scan = int(rng.integers(3, 7))
            self.scan_dir = int(rng.choice([LEFT, RIGHT]))
        if self.target is None:
            a = self._explore()
        else:
            a = greedy_action(env.body, env.grid, self.target, self.stop_within)
        if a == STOP and not env.sees_target and self.face_turns < 12:
            self.face_turns += 1  # arrived, not looking at it: turn towards the nearest point seen
            x, y = env.body.pos
            px, py = min(self.points, key=lambda p: math.dist(p, (x, y)))
            bearing = math.degrees(math.atan2(py - y, px - x)) - env.body.heading * TURN_DEG
            a = LEFT if bearing % 360 < 180 else RIGHT
        self.last = env.body.pos if a == FORWARD else None
        return a

    def _explore(self):
        env, rng = self.env, self.rng
        if self.scan > 0:
            self.scan -= 1
            return self.scan_dir
        if self.room is None:
            todo = [r for r in range(len(self.prior)) if r not in self.visited]
            if not todo:  # everything visited without a sighting (occlusion): search again
                self.visited = set()
                todo = list(range(len(self.prior)))
            centers = [env.house.room_center(r) for r in todo]
            far = env.grid.lookup(env.grid.field_to([env.body.pos]), centers)  # one field ranks all
            score = [3 * self.prior[r] - d / ROOM_M + rng.normal(0, 0.3) for r, d in zip(todo, far)]
            self.room = todo[int(np.argmax(score))]
            self.room_field = env.grid.field_to([env.house.room_center(self.room)])
        if env.grid.lookup(self.room_field, env.body.pos)[0] < 0.75:  # arrived: look around
            self.visited.add(self.room)
            self.room = None
            self.scan = int(rng.integers(4, 12))
            self.scan_dir = int(rng.choice([LEFT, RIGHT]))
            return self._explore()
        return greedy_action(env.body, env.grid, self.room_field, -1.0)


def demonstrate(seed):
    """Run the demonstrator on one episode, within the evaluation budget (500 steps: the paper
    truncates its demonstrations there); returns the frames it acted on, its actions, whether
    each frame shows the target (the grounding label of imitation), the positions it walked through
    (for pictures), success and the episode's info."""
    env = NavEnv(EVAL_STEPS)
    obs, info = env.reset(seed)
    demo = Demonstrator(env, np.random.default_rng(seed + 12345))
    frames = [obs["rgb"]]
    actions = []
    sees = []
    path = [env.body.pos]
    done = False
    while not done:
        sees.append(env.sees_target)
        a = demo.act()
        obs, r, term, trunc, info = env.step(a)
        actions.append(a)
        path.append(env.body.pos)
        done = term or trunc
        if not done:
            frames.append(obs["rgb"])
    return dict(frames=np.stack(frames), actions=np.array(actions, np.int64), sees=np.array(sees),
                path=path, cat=CATEGORIES.index(env.category), seed=seed,
                success=info["success"], spl=info["spl"], oracle=info["oracle_horizon"])


# ---------------------------------------------------------------- perception pretraining
# Our stand-in for the pretrained vision tower the paper's VLM brings: E learns from labels the
# raycaster gives for free (what each strip's columns hit, and how far).
LABELS = len(OBJECTS) + 1 + len(ROOM_TYPES) + 2   # per strip: what (objects, none; wall), how far
WHAT = slice(0, len(OBJECTS) + 1)                 # ... laid out: no object, then each category,
WALL = slice(WHAT.stop, WHAT.stop + len(ROOM_TYPES))  # each room type's wall, the two log depths
DEPTH = slice(WALL.stop, LABELS)
PRETRAIN_SEEDS = 3_000_000     # training houses from here; one more in ten scores E
VIEWS_PER_HOUSE = 100


def strip_labels(cols, strips):
    """Per strip, from render's columns (N, IMG_W, 4): the share of its columns whose ray hits each
    object category or none, the share hitting each room type's wall, the mean log depth of the
    wall, and of the object where one shows (0 where none). (N, P, LABELS) float32."""
    N = len(cols)
    obj = cols[..., 0].astype(int)
    room = cols[..., 1].astype(int)

    def per_strip(x, P=strips):
        return x.reshape(N, P, IMG_W // P, *x.shape[2:])
    what = per_strip(np.eye(len(OBJECTS) + 1)[obj + 1]).mean(2)        # column 0: no object
    wall = per_strip(np.eye(len(ROOM_TYPES))[room]).mean(2)
    shows = per_strip(obj >= 0)
    log_obj = per_strip(np.log(np.where(obj >= 0, cols[..., 2], 1.0)))
    obj_depth = log_obj.sum(2) / np.maximum(shows.sum(2), 1)
    wall_depth = per_strip(np.log(cols[..., 3])).mean(2)
    labels = [what, wall, wall_depth[..., None], obj_depth[..., None]]
    return np.concatenate(labels, -1).astype(np.float32)


def random_views(seed, strips):
    """VIEWS_PER_HOUSE views of training house `seed` from random free poses (at the agent's
    headings): their frames (n, H, W, 3) and the labels of their `strips` strips. Perception
    pretraining's data."""
    rng = np.random.default_rng(seed)
    house = make_house(rng)
    free = np.argwhere(Grid(house).free)
    poses = []
    for iy, ix in free[rng.integers(len(free), size=VIEWS_PER_HOUSE)]:
        x, y = (ix + rng.uniform(0.25, 0.75)) * CELL, (iy + rng.uniform(0.25, 0.75)) * CELL
        poses.append((x, y, int(rng.integers(360 // TURN_DEG))))
    frames, _, cols = render([house] * len(poses), poses)
    return frames, strip_labels(cols, strips)


def encoder_loss(pred, y):
    """Soft cross-entropy on what the strip shows (objects, walls), squared error on the depths."""
    def ce(p, q):
        return -(q * F.log_softmax(p, -1)).sum(-1).mean()
    return (ce(pred[..., WHAT], y[..., WHAT]) + ce(pred[..., WALL], y[..., WALL])
            + F.mse_loss(pred[..., DEPTH], y[..., DEPTH]))


def pretrain_encoder(cfg, device):
    """Perception pretraining, cached in the run folder under a key of what it depends on. Returns
    the frozen encoder and its report: held-out accuracy of the strip's main object category (on
    strips showing one), of its wall's room type, and the seconds spent."""
    torch.manual_seed(cfg.seed)
    path = os.path.join(cfg.out, f"encoder-{encoder_key(cfg)}.pt")
    encoder = Encoder(cfg.strips).to(device)
    report = load_encoder(path, encoder, device)
    if report is not None:
        return encoder.requires_grad_(False).eval(), report
    t0 = time.time()
    houses = -(-cfg.views // VIEWS_PER_HOUSE)          # to train on; then a tenth as many held out
    first = PRETRAIN_SEEDS + cfg.seed * 10_000_000
    seeds = [first + i for i in range(houses + max(1, houses // 10))]
    make = functools.partial(random_views, strips=cfg.strips)
    views = shared(make, seeds, "views", "houses")
    frames = torch.as_tensor(np.concatenate([v[0] for v in views]))
    labels = torch.as_tensor(np.concatenate([v[1] for v in views]))
    n = VIEWS_PER_HOUSE * houses                       # views before n train E, the rest score it
    head = nn.Linear(FEAT, LABELS).to(device)          # a linear probe: features linearly readable
    params = [*encoder.parameters(), *head.parameters()]
    opt = torch.optim.AdamW(params, lr=3e-3, weight_decay=0.0)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: 1 - s / cfg.pretrain_steps)
    gen = torch.Generator().manual_seed(cfg.seed)
    progress = Progress(cfg.pretrain_steps, "pretrain", "steps")
    for step in range(1, cfg.pretrain_steps + 1):
        idx = my_share(torch.randint(n, (256,), generator=gen))            # this rank's part of 256
        pred = head(encoder(frames[idx].to(device)))
        mean = encoder_loss(pred, labels[idx].to(device))     # this rank's mean
        loss = mean * len(idx) / 256                          # its share of the 256's mean
        opt.zero_grad()
        loss.backward()
        sync_grads(nn.ModuleList([encoder, head]))
        opt.step()
        sched.step()
        progress.update(step, loss=mean.item())
    with torch.no_grad():
        pred = head(encoder(frames[n:].to(device))).cpu()
    y = labels[n:]
    objects = slice(1, WHAT.stop)                      # the categories, without "no object"
    has = y[..., objects].sum(-1) > 0.5                # strips mostly showing an object
    object_right = pred[..., objects].argmax(-1) == y[..., objects].argmax(-1)
    wall_right = pred[..., WALL].argmax(-1) == y[..., WALL].argmax(-1)
    report = dict(object_acc=float(object_right[has].float().mean()),
                  wall_acc=float(wall_right.float().mean()),
                  seconds=round(time.time() - t0, 1))
    save_encoder(path, encoder, report)
    return encoder.requires_grad_(False).eval(), report


# ======================================================================= appendix B: the machinery
# What the method calls but a reader of the paper can skip (the reading guide lists its sections).
# ---------------------------------------------------------------- data-parallel ranks
# Every rank runs this same program on its share of the episodes and gradients; these helpers put
# the shares back together in rank order, so each rank holds what one process would have held.
# One process: each is the identity.
def rank():
    return tdist.get_rank() if tdist.is_initialized() else 0


def n_ranks():
    return tdist.get_world_size() if tdist.is_initialized() else 1


def my_share(items, sizes=None):
    """This rank's share of a list: contiguous, in rank order; given sizes, balanced greedily."""
    if sizes is None:
        return items[len(items) * rank() // n_ranks():len(items) * (rank() + 1) // n_ranks()]
    load, mine = [0] * n_ranks(), []
    for i in sorted(range(len(items)), key=lambda i: -sizes[i]):
        r = int(np.argmin(load))
        load[r] += sizes[i]
        if r == rank():
            mine.append(items[i])
    return mine


def gather_ranks(items, everywhere=True):
    """The ranks' lists concatenated in rank order, on every rank or on rank 0 alone (else None)."""
    if n_ranks() == 1:
        return items
    parts = [None] * n_ranks()
    if everywhere:
        tdist.all_gather_object(parts, items)
    else:
        tdist.gather_object(items, parts if rank() == 0 else None, dst=0)
    return None if parts[0] is None else [x for p in parts for x in p]


def all_cat(x):
    """Every rank's rows of a tensor in rank order, and where this rank's start."""
    parts = gather_ranks([x.cpu()])
    return torch.cat(parts).to(x.device), sum(len(p) for p in parts[:rank()])


def sum_ranks(x):
    return sum(gather_ranks([x]))


def sync_grads(module):
    """Sum the ranks' gradients: each rank's loss being its share, one process's gradient."""
    if n_ranks() == 1:
        return
    ps = [p for p in module.parameters() if p.requires_grad]
    flat = torch.cat([(p.grad if p.grad is not None else torch.zeros_like(p)).ravel() for p in ps])
    tdist.all_reduce(flat)
    for p, v in zip(ps, flat.split([p.numel() for p in ps])):
        p.grad = v.view_as(p).clone()


def broadcast_weights(module):
    if n_ranks() > 1:
        flat = nn.utils.parameters_to_vector(module.parameters())
        tdist.broadcast(flat, 0)
        nn.utils.vector_to_parameters(flat, module.parameters())


def apply_grads(policy, opt, loss):
    """One optimiser step on `loss` (imitation's and PPO's), the ranks' gradients summed and
    clipped to norm 1; returns the norm before clipping. Where we depart from the paper: it names
    no clipping; ours bounds every step (verl's actor clips at 1.0 by default)."""
    opt.zero_grad()
    loss.backward()
    sync_grads(policy)
    norm = torch.nn.utils.clip_grad_norm_(policy.trainable(), 1.0)
    opt.step()
    return norm


def shared(fn, items, label, unit, everywhere=True, **show):
    """[fn(x) for x in items], each rank doing its share; progress lines show show's metrics."""
    mine, out = my_share(items), []
    progress = Progress(len(mine), label, unit, per_rank=True)
    for x in mine:
        out.append(fn(x))
        progress.update(len(out), **{k: f(out) for k, f in show.items()})
    return gather_ranks(out, everywhere)


_interrupted = False  # set by the first Ctrl-C or SIGTERM


def _interrupt(signum, frame):
    """The first Ctrl-C or SIGTERM raises KeyboardInterrupt; a second must not cut the saving
    short (save_interrupted), so it does nothing. One a finalizer swallows is raised again at the
    next progress line (Progress.update)."""
    global _interrupted
    if not _interrupted:
        _interrupted = True
        raise KeyboardInterrupt


def catch_interrupts(sigterm):
    """Ctrl-C saves what training has, and so does SIGTERM given _interrupt (a program's), not
    SIG_DFL (a rank's: another rank failed). Python need not print an interrupt a finalizer
    swallows: Progress.update raises it again."""
    signal.signal(signal.SIGINT, _interrupt)
    signal.signal(signal.SIGTERM, sigterm)
    hook = sys.unraisablehook
    sys.unraisablehook = lambda u: None if u.exc_type is KeyboardInterrupt else hook(u)


def cores():
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


class OneLine(Exception):
    """A rank's one-line error (its sys.exit), which launch says once, whichever rank saw it first:
    each rank meets a missing checkpoint, say, and rank 0 may be stopped before it could say it."""


@record  # a rank's exception, written where launch (or torchrun) reads it
def _rank_main(device, fn, args, launched=False):
    """One rank: it joins the process group (gloo on CPU, nccl on CUDA: one GPU a rank) at the
    address torchrun or launch set in the environment; rank 0 alone prints."""
    catch_interrupts(signal.SIG_DFL)
    r, n = int(os.environ["RANK"]), int(os.environ["WORLD_SIZE"])
    if device.type == "cuda":
        torch.cuda.set_device(int(os.environ.get("LOCAL_RANK", r)) % torch.cuda.device_count())
    tdist.init_process_group("nccl" if device.type == "cuda" else "gloo", rank=r, world_size=n)
    torch.set_num_threads(max(1, cores() // n))
    if r:
        sys.stdout = sys.stderr = open(os.devnull, "w")
    try:  # the code's one-line error, or an interrupted run's notice: rank 0's reaches stderr
        return fn(*args)
    except SystemExit as e:  # under launch, an error is said by launch (an interrupt, by rank 0)
        if launched and isinstance(e.code, str) and not _interrupted:
            raise OneLine(e.code) from None
        raise
    finally:
        tdist.destroy_process_group()


def launch(fn, n, *args, device=torch.device("cpu")):
    """fn(*args) on n local ranks, started by torch's elastic launcher (what torchrun runs): every
    rank's result, or one line for the first failure (exit 1). A failed rank stops the others at
    once (SIGTERM: no half-trained checkpoint); Ctrl-C reaches each rank as SIGINT, a second one
    SIGTERM with 30 s to save (save_interrupted ignores it), then SIGKILL."""
    from torch.distributed.launcher.api import LaunchConfig, elastic_launch
    for name in ("torch.distributed.elastic", "torch.multiprocessing"):  # our line, not its logs
        logging.getLogger(name).setLevel(logging.CRITICAL)
    config = LaunchConfig(min_nodes=1, max_nodes=1, nproc_per_node=n, rdzv_backend="c10d",
                          rdzv_endpoint="127.0.0.1:0", max_restarts=0, run_id="longnav",
                          signals_to_handle="SIGINT", monitor_interval=0.05)
    if signal.getsignal(signal.SIGTERM) is _interrupt:  # a program's SIGTERM saves as Ctrl-C;
        # sent to the ranks too (kill -TERM -PGID, slurm), it stops them unsaved: SIG_DFL there
        signal.signal(signal.SIGTERM, lambda *_: os.kill(os.getpid(), signal.SIGINT))
    try:
        results = elastic_launch(config, _rank_main)(device, fn, args, True)
    except SignalException:
        sys.exit(1)  # rank 0 has said where it saved
    except ChildFailedError as e:
        r, f = min(e.failures.items())  # the ranks torch saw fail first, not those it stopped
        if not isinstance(f.message, dict):  # no exception recorded: killed, or rank 0's notice
            died = f"error: rank {r} died (exit {f.exitcode})"
            sys.exit(1 if (r, f.exitcode) == (0, 1) else died)
        kind, _, text = f.message["message"].partition(": ")  # an exception: its last line
        sys.exit(text if kind == "OneLine" else
                 f"error: rank {r} failed: {kind}: {(text.strip().splitlines() or [''])[-1]}")
    return [results[r] for r in range(n)]


# ---------------------------------------------------------------- caches and checkpoints
# A cache's key hashes what it depends on, named explicitly: the source of the code it runs, the
# values of the module constants it reads (by name), and its settings. Moving or renaming a section
# changes no key; editing anything listed makes the cache anew.
WORLD_CODE = (Obj, House, make_house, _place, surface_distance, Grid, goal_fields, Body, shade,
              render)
WORLD_CONSTANTS = ("ACTIONS", "STEP_M", "TURN_DEG", "AGENT_R", "CAM_H", "HFOV_DEG", "SUCCESS_M",
                   "EVAL_STEPS", "SLACK", "SPL_BONUS", "ROOM_M", "WALL_R", "WALL_H", "DOOR_M",
                   "CELL", "GRID_SIZES", "EXTRA_DOOR", "FAR_STARTS", "FAR_QUANTILE", "CATEGORIES",
                   "OBJECTS", "ROOM_TYPES", "STRAY", "WALLS", "OBJS", "AGENT", "_OFF", "IMG_H",
                   "IMG_W", "FOCAL", "COL_ANGLES", "CEILING", "FLOOR", "_BACKGROUND", "PALETTE",
                   "HEIGHTS", "_RAYS", "_EDGES", "_BOTH")
_source = lru_cache(maxsize=None)(inspect.getsource)  # it parses the whole file to find a class
DEMO_ARRAYS = ("frames", "actions", "sees")  # per-step arrays of a demonstration, as cached


def cache_key(code, constants, *settings):
    h = hashlib.sha1(repr(settings).encode())
    for obj in code:
        h.update(_source(obj).encode())
    for name in constants:
        value = globals()[name]
        h.update(name.encode())
        h.update(value.tobytes() if isinstance(value, np.ndarray) else repr(value).encode())
    return h.hexdigest()[:10]


def demos_key(cfg):
    code = WORLD_CODE + (episode, greedy_action, NavEnv, look, Demonstrator, demonstrate,
                         make_demos)
    constants = WORLD_CONSTANTS + ("CHECK_P", "CHECK_M", "CHECKS", "TRAIN_SEEDS", "DEMO_ARRAYS")
    return cache_key(code, constants, cfg.seed, cfg.demos)


def encoder_key(cfg):
    code = WORLD_CODE + (Encoder, strip_labels, random_views, encoder_loss, pretrain_encoder)
    constants = WORLD_CONSTANTS + ("FEAT", "LABELS", "WHAT", "WALL", "DEPTH", "PRETRAIN_SEEDS",
                                   "VIEWS_PER_HOUSE")
    return cache_key(code, constants, cfg.seed, cfg.views, cfg.pretrain_steps, cfg.strips)


def make_demos(cfg):
    """Demonstrations on training houses, cached in the run folder under a key of everything they
    depend on (demos_key); else made, each rank its share: rank 0 receives them all and writes the
    cache, which the other ranks then read."""
    path = os.path.join(cfg.out, f"demos-{demos_key(cfg)}.npz")

    def load():
        z = np.load(path)
        ends = np.cumsum(z["lengths"])
        arrays = zip(*(np.split(z[k], ends[:-1]) for k in DEMO_ARRAYS), z["cats"])
        return [dict(zip(DEMO_ARRAYS, a), cat=int(c)) for *a, c in arrays]
    try:
        demos = load()
        print(f"loaded {len(demos)} demonstrations from {path}")
        return demos
    except FileNotFoundError:
        pass
    except Exception as e:  # a torn or foreign file: make it again
        print(f"demo cache {path} unreadable ({type(e).__name__}); regenerating")
    seeds = [TRAIN_SEEDS + cfg.seed * 10_000_000 + i for i in range(cfg.demos)]
    rate = {"success": lambda ds: 100 * np.mean([d["success"] for d in ds])}
    demos = shared(demonstrate, seeds, "demos", "demos", everywhere=False, **rate)  # rank 0's: all
    if rank() == 0:
        lengths = np.array([len(d["actions"]) for d in demos])
        cats = np.array([d["cat"] for d in demos])
        steps = {k: np.concatenate([d[k] for d in demos]) for k in DEMO_ARRAYS}
        save_atomic(path, lambda f: np.savez(f, lengths=lengths, cats=cats, **steps))
        print(f"demonstrator: {100 * np.mean([d['success'] for d in demos]):.1f} % success, "
              f"{lengths.mean():.0f} steps on average; cached in {path}")
    if n_ranks() > 1:
        tdist.barrier()
    if rank():
        return load()
    return [dict({k: d[k] for k in DEMO_ARRAYS}, cat=d["cat"]) for d in demos]  # not read back


def load_encoder(path, encoder, device):
    """Load the encoder cached at path and return its report; None if absent, torn or foreign."""
    if not os.path.exists(path):
        return None
    try:
        ck = torch.load(path, map_location=device, weights_only=True)
        encoder.load_state_dict(ck["encoder"])
    except Exception as e:
        print(f"encoder cache {path} unreadable ({type(e).__name__}); pretraining again")
        return None
    print(f"loaded the pretrained encoder from {path} (held-out object accuracy "
          f"{100 * ck['report']['object_acc']:.1f} %)")
    return ck["report"]


def save_encoder(path, encoder, report):
    save_atomic(path, lambda f: torch.save(dict(encoder=encoder.state_dict(), report=report), f))
    print(f"encoder: held-out strips, main object {100 * report['object_acc']:.1f} % right, "
          f"wall's room type {100 * report['wall_acc']:.1f} %; {report['seconds']:.0f} s; "
          f"cached in {path}")


def save_atomic(path, write):
    """Rank 0 writes through a temporary file and renames it: a killed run leaves no torn
    checkpoint, record, cache or picture (metrics lines are appended; readers skip a torn one)."""
    if rank() == 0:
        os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
        tmp = f"{path}.tmp{os.getpid()}"
        try:
            with open(tmp, "wb") as f:
                write(f)
            os.replace(tmp, path)
        finally:  # a write cut off leaves no temporary file either
            with contextlib.suppress(FileNotFoundError):
                os.remove(tmp)


def digest(state):
    """A fingerprint of a state dict's weights."""
    data = b"".join(t.cpu().numpy().tobytes() for t in state.values())
    return hashlib.sha1(data).hexdigest()[:16]


def save_checkpoint(path, policy, opt, cfg, **extra):
    state = dict(model=policy.state_dict(), dims=policy.dims, optimizer=opt.state_dict(),
                 config=dataclasses.asdict(cfg), **extra)  # model: the frozen encoder's too
    save_atomic(path, lambda f: torch.save(state, f))


def save_interrupted(path, policy, opt, cfg, unit, done, **extra):
    """Save the `done` steps or updates of a stage cut off, marked interrupted, and end the run;
    a rank ignores the SIGTERM launch sends at a second Ctrl-C until it has saved."""
    term = signal.signal(signal.SIGTERM, signal.SIG_IGN)
    save_checkpoint(path, policy, opt, cfg, **{unit: done}, interrupted=True, **extra)
    signal.signal(signal.SIGTERM, term)
    sys.exit(f"\ninterrupted at {unit} {done}: checkpoint saved to {path}")


def make_command(path):
    """What makes the checkpoint at path: --stage sft its sft.pt, --stage rl an rl-*.pt."""
    out, name = os.path.dirname(path) or ".", os.path.basename(path)
    if name == "sft.pt":
        return f"python longnav.py --stage sft --out {out}"
    if name.startswith("rl-"):
        return f"python longnav.py --stage rl --out {out}, with the options of the run it names"
    return "python longnav.py --stage sft or rl (they write sft.pt and rl-*.pt in --out)"


def start_notes(path, ck, cfg):
    """A note where a stage starts from a checkpoint an interrupted run left, or one trained at
    another --delta (allowed: the bench sweeps it)."""
    if ck.get("interrupted"):
        unit = "step" if ck.get("stage") == "sft" else "update"
        print(f"note: {path} is from an interrupted run; its weights hold {unit} {ck.get(unit)}")
    trained_at = ck.get("config", {}).get("delta", cfg.delta)
    if trained_at != cfg.delta:
        print(f"note: --delta {cfg.delta} here; {path} was trained at {trained_at}")


def load_checkpoint(path, device, make_with):
    """(policy, checkpoint dict); a missing, corrupt or mismatched file is one error line."""
    if not os.path.exists(path):
        sys.exit(f"error: no checkpoint at {path}; make it with: {make_with}")
    try:
        ck = torch.load(path, map_location=device, weights_only=True)
        policy = Policy(**ck["dims"]).to(device)
        policy.load_state_dict(ck["model"])
    except Exception as e:
        sys.exit(f"error: {path} is not a readable longnav checkpoint ({type(e).__name__}: "
                 f"{str(e)[:120]}); delete it and run: {make_with}")
    return policy, ck


# ---------------------------------------------------------------- metrics and progress lines
class Progress:
    """A line at the first item, then every few seconds: done/total, metrics, throughput, ETA."""

    def __init__(self, total, label, unit, every=3.0, per_rank=False):
        if per_rank and n_ranks() > 1:  # counting rank 0's share
            label += f", rank 0 of {n_ranks()}"
        self.total, self.label, self.unit, self.every = total, label, unit, every
        self.t0 = self.last = time.time()

    def update(self, done, **metrics):
        if _interrupted:  # an interrupt a finalizer swallowed (see _interrupt)
            raise KeyboardInterrupt
        now = time.time()
        if now - self.last < self.every and 1 < done < self.total:
            return
        self.last = now
        rate = done / max(now - self.t0, 1e-9)
        shown = "".join(f" {k} {v:.3g}" for k, v in metrics.items())
        print(f"[{self.label}] {done}/{self.total}{shown} | {rate:.3g} {self.unit}/s | "
              f"ETA {(self.total - done) / max(rate, 1e-9):.0f}s", flush=True)


def log_metrics(path, record, mode="a"):
    if rank() == 0:
        with open(path, mode) as f:
            f.write(json.dumps(record) + "\n" if record else "")


def finish(stage, summary, metrics_path=None):
    """Every stage ends with one JSON line of its headline figures (sft's and rl's: also the last
    line of their metrics file)."""
    summary = {"stage": stage, **summary}
    if metrics_path:
        log_metrics(metrics_path, summary)
        if rank() == 0:  # (the others might read the metrics file half-written)
            print(f"curves:     {learning_curves(os.path.dirname(metrics_path))}")
    print(json.dumps(summary))
    return summary


def print_table(rows, cfg):
    """Print rows of (name, summary) in the shape of the paper's multi-turn table."""
    n = rows[0][1]
    where = (f"seeds {EVAL_SEEDS}..{EVAL_SEEDS + n['episodes'] - 1}" if cfg.eval_set == "standard"
             else f"the long-horizon set: {n['episodes']} beyond 200 steps from seed {LONG_SEEDS}")
    print(f"\nHeld-out houses ({where}), SR / SPL in %:\n"
          f"{'':<22}{'Overall':>14}{'<50':>14}{'50-200':>14}{'>200':>14}")
    print(f"{'':<22}" + "      SR   SPL" * 4)
    for name, m in rows:
        cells = [m] + [m["bins"][b] for b in BINS]
        print(f"{name:<22}" + "".join(f"  {c['sr']:6.1f}{c['spl']:6.1f}" for c in cells))
    cells = [n] + [n["bins"][b] for b in BINS]
    print(f"{'episodes':<22}" + "".join(f"{c['episodes']:>14}" for c in cells))


@torch.no_grad()
def instruction_check(policy, cfg, n):
    """Does the policy read its goal? The mean p(STOP) at the STOP steps of n demonstrations in
    unseen houses under the right goal, and under the wrong ones (far lower if it reads it)."""
    demos = attach_features(policy, [demonstrate(CHECK_SEEDS + i) for i in range(n)], cfg.delta)
    stop = torch.tensor(np.concatenate([d["actions"] for d in demos]) == STOP, device=policy.device)
    p = []
    for shift in range(len(CATEGORIES)):
        goals = [dict(d, cat=(d["cat"] + shift) % len(CATEGORIES)) for d in demos]
        logits, is_act, _ = policy(goals)
        p.append(float(F.softmax(logits[is_act], -1)[stop, STOP].mean()))
    return dict(right=p[0], wrong=float(np.mean(p[1:])))


def describe(policy, demos, delta):
    kept = np.mean(np.concatenate([d["keep"][1:].ravel() for d in demos]))
    trainable = sum(p.numel() for p in policy.trainable())
    frozen = sum(p.numel() for p in policy.encoder.parameters())
    print(f"policy: {trainable:,} trainable parameters beside the frozen encoder's {frozen:,}; "
          f"delta {delta} keeps {100 * kept:.0f} % of visual tokens after the first frame")


def report_sft(cfg, untrained, trained, check, losses, pretrained, t0, ck_path, metrics):
    print_table([("No Training", untrained), (f"SFT ({cfg.sampling})", trained)], cfg)
    print(f"instruction check: p(STOP) at the demonstrator's stops {check['right']:.3f} with the "
          f"right goal, {check['wrong']:.3f} with a wrong one (a grounded policy: far lower)")
    print(f"checkpoint: {ck_path}\nmetrics:    {metrics}")
    accuracy = dict(object=pretrained["object_acc"], wall=pretrained["wall_acc"])
    return finish("sft", dict(untrained=untrained, trained=trained, instruction=check,
                              loss_first=losses[0], loss_last=float(np.mean(losses[-20:])),
                              encoder_accuracy=accuracy, pretrain_seconds=pretrained["seconds"],
                              seconds=round(time.time() - t0, 1)), metrics)


def value_error(G, V):
    """The paper's VE (Tab. Horizon): |G - V| at every step, overall and split at t = 200, a
    per-step stand-in for the paper's bins of episodes by oracle horizon (the kernels stage's)."""
    err = np.abs(np.concatenate(G) - np.concatenate(V))
    t = np.concatenate([np.arange(len(g)) for g in G])
    return {"all": err, "t<200": err[t < 200], "t>=200": err[t >= 200]}


def correlation(G, feature):
    """Pearson correlation of the returns G with a step feature over all steps (Tab. Feature)."""
    g, f = np.concatenate(G), np.concatenate(feature).astype(float)
    return float(np.corrcoef(g, f)[0, 1]) if g.std() > 0 and f.std() > 0 else 0.0


class RLMeter:
    """What an RL run measures on its buffers beside training: every kernel's value error (so that
    kernels compare without run-to-run noise) and the returns' correlations with step features."""

    def __init__(self, cfg):
        self.cfg, self.records = cfg, []
        self.ve = {k: {b: np.zeros(2) for b in VE_RANGES} for k in KERNELS}  # sums and counts
        self.seconds = np.zeros(2)  # in rollouts, in all

    def record(self, u, buffer, trajs, trained, stats, seconds, t_rollout, sigma):
        """The update's metrics record; trained: the training kernel's (A, G, V) from rl_update,
        sigma its bandwidth (the other Gaussian kernel's too); --sigma auto records it."""
        cfg, G = self.cfg, trained[1]
        rewards, groups, dists = zip(*buffer)
        ve = {k: {} for k in KERNELS}
        for k in KERNELS:
            est = trained if k == cfg.kernel else hapo_advantages(
                rewards, groups, len(trajs), k, sigma, cfg.gamma, dists=dists)
            for b, e in value_error(*est[1:]).items():
                ve[k][b] = float(e.mean()) if len(e) else None
                self.ve[k][b] += e.sum(), len(e)
        self.seconds += t_rollout, seconds
        self.records.append(dict(
            update=u, episodes=u * ROLLOUT_BATCH,
            sr=100 * float(np.mean([t["success"] for t in trajs])),
            ret=float(np.mean([t["rewards"].sum() for t in trajs])),
            steps=float(np.mean([len(t["actions"]) for t in trajs])),
            seconds=round(seconds, 2), rollout_share=round(t_rollout / seconds, 3),
            corr_t=correlation(G, [np.arange(len(g)) for g in G]),
            corr_d=correlation(G, [t["dist"][:-1] for t in trajs]),
            **{("ve" if b == "all" else f"ve_{b}"): x for b, x in ve[cfg.kernel].items()},
            ve_by_kernel=ve, **({"sigma": sigma_text(sigma)} if cfg.sigma == "auto" else {}),
            **{k: float(np.mean([s[k] for s in stats])) for k in stats[0]}))
        return self.records[-1]

    def value_errors(self):
        """Each kernel's value error over every update's steps."""
        return {k: {b: float(s / n) if n else None for b, (s, n) in v.items()}
                for k, v in self.ve.items()}


def sigma_text(sigma):
    """A bandwidth as names print it: 30, inf, auto."""
    return sigma if sigma == "auto" else f"{sigma:g}"


def run_name(cfg):
    sigma = f"-s{sigma_text(cfg.sigma)}" if cfg.kernel in GAUSSIAN else ""
    sparse = "-sparse" if cfg.reward == "sparse" else ""
    seed = f"-seed{cfg.seed}" if cfg.seed else ""  # runs of other training seeds beside seed 0's
    return f"rl-{cfg.kernel}{sigma}{sparse}{seed}"


def kernel_name(kernel, sigma):
    """A kernel as the paper's Table IV (multi-turn RL) names it."""
    return {"constant": "sigma=inf", "trajectory": "per-traj",
            "timestep": f"sigma={sigma_text(sigma)}", "distance": f"distance, {sigma_text(sigma)}"
            }[kernel]


def row_label(cfg):
    """The run's row in the paper's Table IV."""
    label = f"HAPO ({kernel_name(cfg.kernel, cfg.sigma)})"
    if cfg.reward == "sparse":  # the paper's REINFORCE++ row: one baseline for all, 1/0 outcome
        return "REINFORCE++ (sparse)" if cfg.kernel == "constant" else label + " sparse"
    return label


def report_rl(cfg, before, after, meter, evals, u, t0, ck_path, metrics):
    label, recs = row_label(cfg), meter.records
    print_table([("SFT", before), (label, after)], cfg)
    by_kernel = meter.value_errors()
    print("value error |G - V| of each kernel's baseline on the same buffers (trained with: *):")
    for k, v in by_kernel.items():
        cells = [f"{b} {x:.3f}" if x is not None else f"{b} -" for b, x in v.items()]
        print(f"  {k + (' *' if k == cfg.kernel else ''):<14}" + "  ".join(cells))
    corr_G = {f: float(np.mean([r[c] for r in recs])) for f, c in (("timestep", "corr_t"),
                                                                   ("distance", "corr_d"))}
    print(f"correlation of the returns G with the steps taken {corr_G['timestep']:.3f}, with the "
          f"goal's distance {corr_G['distance']:.3f}")
    share = meter.seconds[0] / max(meter.seconds[1], 1e-9)
    print(f"{meter.seconds[1]:.0f} s in updates, {100 * share:.0f} % of it in rollouts")
    texts = [r["sigma"] for r in recs if "sigma" in r]  # --sigma auto's choices
    chosen = {s: texts.count(s) for s in map(sigma_text, SIGMA_GRID) if s in texts}
    if cfg.sigma == "auto":
        print("sigma chosen (updates): " + ", ".join(f"{s} ({n})" for s, n in chosen.items()))
    print(f"checkpoint: {ck_path}\nmetrics:    {metrics}")
    return finish("rl", dict(kernel=cfg.kernel, sigma=cfg.sigma if cfg.kernel in GAUSSIAN else None,
                             reward=cfg.reward, row=label, before=before, after=after,
                             value_error=by_kernel[cfg.kernel], value_error_by_kernel=by_kernel,
                             return_correlation=corr_G, episodes=u * ROLLOUT_BATCH, evals=evals,
                             rollout_share=share, seconds=round(time.time() - t0, 1),
                             **({"sigma_chosen": chosen} if cfg.sigma == "auto" else {})), metrics)


# ---------------------------------------------------------------- evaluation seeds and the table
# One evaluation's SR moves with its sampling seed, one RL run's more with its training seed: a
# checkpoint is scored over evaluation seeds 0..N-1, and each RL row of the paper's table is
# trained over several training seeds, all from the one SFT checkpoint.
# The RL rows, (kernel, reward), trained in pairs, each pair over every training seed before the
# next: the headline (sigma = 30, sigma = inf), then REINFORCE++ and the mechanism row (sparse
# distance: the baseline that predicts most of a sparse return), then Tab. Feature's two.
TABLE_RUNS = (("timestep", "dense"), ("constant", "dense"), ("constant", "sparse"),
              ("distance", "sparse"), ("trajectory", "dense"), ("distance", "dense"))
# The paired comparisons of the paper's claims: RL beats imitation, sparse RL does not, dense
# rewards beat sparse ones, the timestep kernel beats sigma = inf, per-traj and distance, and a
# baseline that predicts more of the return makes a better policy (sparse distance, REINFORCE++).
TABLE_PAIRS = ((("timestep", "dense"), "SFT"), (("constant", "sparse"), "SFT"),
               (("constant", "dense"), ("constant", "sparse")),
               (("timestep", "dense"), ("constant", "dense")),
               (("timestep", "dense"), ("trajectory", "dense")),
               (("timestep", "dense"), ("distance", "dense")),
               (("distance", "sparse"), ("constant", "sparse")))
VE_RANGES = ("all", "t<200", "t>=200")  # the steps an RL run averages VE over (value_error)
# Options that say how a run runs, not what it trains (sampling is keyed by episode, and the ranks'
# summed gradients are one process's).
NOT_TRAINING = ("stage", "out", "device", "ranks", "eval_episodes", "eval_every", "checkpoint",
                "eval_seeds", "train_seeds")


LONG_SEEDS = 100_000  # the long-horizon set scans held-out episodes from here up


def long_horizon_seeds(cfg):
    """--eval-set long: the first eval_episodes held-out episodes from LONG_SEEDS up whose oracle
    horizon is beyond 200 steps (the paper's ">200" bin), scanned once (each rank its share of
    each 64) and cached in the run folder under a key of the world's code."""
    key = cache_key(WORLD_CODE + (episode, greedy_action, horizon_bin, long_horizon_seeds),
                    WORLD_CONSTANTS + ("LONG_SEEDS",), cfg.eval_episodes)
    path = os.path.join(cfg.out, f"long-{key}.json")
    with contextlib.suppress(OSError, ValueError), open(path) as f:
        return json.load(f)
    seeds, scanned = [], LONG_SEEDS
    while len(seeds) < cfg.eval_episodes:
        mine = my_share(list(range(scanned, scanned + 64)))
        scanned += 64
        seeds += gather_ranks([s for s in mine if horizon_bin(episode(s)[5]) == ">200"])
    seeds = seeds[:cfg.eval_episodes]
    save_atomic(path, lambda f: f.write(json.dumps(seeds).encode()))
    return seeds


def held_out(policy, cfg, label):
    """The held-out episodes, each rank rolling out its share (sampling keyed by the run seed and
    the episode seed: the same episodes for any number of ranks), all of them on every rank."""
    seeds = list(range(EVAL_SEEDS, EVAL_SEEDS + cfg.eval_episodes))
    seeds = my_share(long_horizon_seeds(cfg) if cfg.eval_set == "long" else seeds)
    keys = [(cfg.seed, s) for s in seeds]
    episodes = rollout(policy, seeds, keys, EVAL_STEPS, cfg.delta, rows=32, label=f"eval {label}")
    return gather_ranks(episodes)


def mean_and_std(summaries):
    """The mean and standard deviation (n - 1; 0 for one) of summaries' figures, field by field."""
    def each(ms, stat):
        return {k: each([m[k] for m in ms], stat) if isinstance(ms[0][k], dict)
                else stat([m[k] for m in ms]) for k in ms[0]}
    mean = each(summaries, lambda x: float(np.mean(x)))
    return mean, each(summaries, lambda x: float(np.std(x, ddof=1)) if len(x) > 1 else 0.0)


def recorded_eval(policy, stem, cfg, seeds=None):
    """policy's held-out tables under evaluation seeds (default 0..eval_seeds-1), their mean and
    spread, per-episode figures; a seed stem.eval.json holds for these weights is read back. A
    record is keyed by the weights and the settings, not the code (a result, not a cache): after
    editing the world or the rollout, delete the .eval.json files. One record a file: a rollout
    under other settings (--eval-episodes, --delta) replaces it."""
    seeds = list(range(cfg.eval_seeds)) if seeds is None else seeds
    path = stem + (".long" if cfg.eval_set == "long" else "") + ".eval.json"
    identity = dict(weights=digest(policy.state_dict()), dims=policy.dims,
                    episodes=cfg.eval_episodes, delta=cfg.delta)
    known, oracle = {}, None  # evaluation seed: (summary, per-episode figures)
    with contextlib.suppress(Exception), open(path) as f:  # absent, torn, foreign: rolled out anew
        rec = json.load(f)
        by_seed = dict(zip(rec["eval_seeds"], zip(rec["seeds"], rec["per_episode"]), strict=True))
        if {k: rec[k] for k in identity} == identity:
            if all(len(e["success"]) == len(rec["oracle"]) == cfg.eval_episodes
                   for _, e in by_seed.values()):
                known, oracle = by_seed, rec["oracle"]
    known, oracle = gather_ranks([(known, oracle)])[0]  # rank 0's reading: it alone writes
    missing = [k for k in seeds if k not in known]
    for k in missing:
        label = f"{os.path.basename(path)[:-len('.eval.json')]} {k}"
        eps = held_out(policy, dataclasses.replace(cfg, seed=k), label)
        known[k] = (summarize(eps), dict(success=[bool(e["success"]) for e in eps],
                                         spl=[float(e["spl"]) for e in eps],
                                         steps=[int(e["steps"]) for e in eps]))
        oracle = [int(e["oracle"]) for e in eps]  # the same episodes for every seed

    def record(ks):
        mean, std = mean_and_std([known[k][0] for k in ks])
        return dict(identity, checkpoint=stem, eval_seeds=ks, seeds=[known[k][0] for k in ks],
                    mean=mean, std=std, per_episode=[known[k][1] for k in ks], oracle=oracle)
    if missing:
        save_atomic(path, lambda f: f.write(json.dumps(record(sorted(known))).encode()))
    else:
        print(f"evaluation of {os.path.basename(stem)} read from {path}")
    return record(seeds)


def scored(policy, stem, cfg):
    """The held-out table under the run's own seed, recorded for --stage eval and table."""
    return recorded_eval(policy, stem, cfg, [cfg.seed])["seeds"][0]


def newest_checkpoint(out):
    """The newest RL checkpoint in the run folder, else its sft.pt."""
    rl = sorted((os.path.join(out, f) for f in os.listdir(out)
                 if f.startswith("rl-") and f.endswith(".pt")), key=os.path.getmtime)
    return rl[-1] if rl else os.path.join(out, "sft.pt")


def stage_eval(cfg, device):
    """A checkpoint's held-out table over evaluation seeds 0..N-1, their mean and spread."""
    path = cfg.checkpoint or newest_checkpoint(cfg.out)
    policy, ck = load_checkpoint(path, device, make_command(path))
    start_notes(path, ck, cfg)
    rec = recorded_eval(policy, path[:-3] if path.endswith(".pt") else path, cfg)
    print_table([(f"eval seed {k}", m) for k, m in zip(rec["eval_seeds"], rec["seeds"])]
          + [("mean", rec["mean"])], cfg)
    std = rec["std"]
    print(f"spread over the seeds (standard deviation): SR {std['sr']:.1f}, SPL {std['spl']:.1f}; "
          + ", ".join(f"{b} {std['bins'][b]['sr']:.1f}" for b in BINS))
    return finish("eval", dict(checkpoint=path, eval_seeds=rec["eval_seeds"], seeds=rec["seeds"],
                               mean=rec["mean"], std=rec["std"]))


def overwrite_note(path, cfg, stage):
    """One line before a stage overwrites a checkpoint that was trained with other options."""
    names = [f.name for f in dataclasses.fields(Config) if stage in f.metadata["stages"]]
    with contextlib.suppress(Exception):  # absent, torn or foreign: nothing to say
        theirs = torch.load(path, map_location="cpu", weights_only=True)["config"]
        other = [n for n in names if n not in NOT_TRAINING and theirs[n] != getattr(cfg, n)]
        if other:
            flags = ", ".join(f"--{n.replace('_', '-')} {theirs[n]}" for n in other)
            print(f"note: {path}, trained with other {flags}, is overwritten now (another --out"
                  + (" holding a copy of sft.pt" if stage == "rl" else "") + " keeps both)")


def run_is_complete(path, cfg, start):
    """Is path the whole run cfg asks for: every update, its options, begun from digest start?"""
    mine = {k: v for k, v in dataclasses.asdict(cfg).items() if k not in NOT_TRAINING}
    with contextlib.suppress(Exception):  # absent, torn or foreign: train it
        ck = torch.load(path, map_location="cpu", weights_only=True)
        whole = ck["update"] == cfg.episodes // ROLLOUT_BATCH and not ck.get("interrupted")
        return whole and ck["start"] == start and mine == {k: ck["config"].get(k) for k in mine}
    return False


def run_summary(stem):
    """The summary line ending the RL run's metrics stem.jsonl, else None."""
    with contextlib.suppress(OSError, ValueError, IndexError, AttributeError):
        with open(stem + ".jsonl") as f:
            last = json.loads(f.readlines()[-1])
        keys = {"seconds", "value_error_by_kernel", "return_correlation"}
        return last if last.get("stage") == "rl" and keys <= last.keys() else None
    return None


def paired_difference(a, b, rng, n=2000):
    """The mean of a - b, (training seeds, evaluation seeds, episodes) paired cell by cell, and a
    bootstrap 95 % interval resampling the three independently (crossed), alike for both."""
    d = np.asarray(a, float) - np.asarray(b, float)

    def counts(m):  # how often each of m items is drawn in each of n resamples of m
        return np.stack([np.bincount(rng.integers(m, size=m), minlength=m) for _ in range(n)])
    # a resample's mean: every cell weighted by how often its seed, seed and episode were drawn
    boots = np.einsum("nk,ns,ne,kse->n", *map(counts, d.shape), d, optimize=True) / d.size
    lo, hi = np.percentile(boots, [2.5, 97.5])
    return float(d.mean()), float(lo), float(hi)


def md_row(*cells):
    """A row of a Markdown table (table.md's and kernels.md's)."""
    return "| " + " | ".join(map(str, cells)) + " |"


def table_report(records, summaries, cfg, long):
    """Table IV in one pass over the records: each row over its runs (one run: over its evaluation
    seeds) on both sets; TABLE_PAIRS' differences over the training seeds both rows have (SFT:
    every run's), beyond 200 steps on the long-horizon set; Tab. Horizon and Tab. Feature from the
    RL runs' summary lines. Returns the rows, the pairs and the Markdown."""
    def pm(m, s):  # SR and SPL, mean ± standard deviation
        return " / ".join(f"{m[k]:.1f} ± {s[k]:.1f}" for k in ("sr", "spl"))

    def spread(recs):  # over runs; one run: over its evaluation seeds
        return mean_and_std([r["mean"] for r in recs]) if len(recs) > 1 else (
            recs[0]["mean"], recs[0]["std"])

    def known(xs):  # the runs' figures where known: their mean, " ± " their n - 1 spread if 2+
        xs = [x for x in xs if x is not None]
        if not xs:
            return None, ""
        return float(np.mean(xs)), f" ± {np.std(xs, ddof=1):.3f}" if len(xs) > 1 else ""
    head = ("row", "runs", "± over", "SR / SPL", "<50", "50-200", ">200", "long set", "run min")
    lines = [f"Held-out houses (episodes {EVAL_SEEDS}-{EVAL_SEEDS + cfg.eval_episodes - 1}; the "
             f"long set: {cfg.eval_episodes} held-out episodes beyond 200 steps from "
             f"{LONG_SEEDS}), evaluation seeds 0-{cfg.eval_seeds - 1}; SR / SPL in %, mean ± "
             f"standard deviation; run min: a row's `--stage rl` runs' mean wall time (their "
             f"evaluations included).", "", md_row(*head), md_row(*["---"] * len(head))]
    kernels = " / ".join(kernel_name(k, cfg.sigma) for k in KERNELS)
    horizon = ["", "Tab. Horizon and Tab. Feature: the value error |G - V| of every kernel's "
               "baseline, all computed on the row's own buffers at every update (the trained "
               "kernel's with the run's own estimator, the others with HAPO's leave-one-out; the "
               "smallest in bold), and the returns' correlation with the steps taken and with the "
               "goal's distance; the mean over the row's runs ± their standard deviation. Sparse "
               "rows' returns are on another scale.", "",
               md_row("row", "runs", f"all steps: {kernels}", "t < 200 (the same order)",
                      "t >= 200", "corr(G, t) / corr(G, d)"), md_row(*["---"] * 6)]
    rows = {}
    for label, recs in records.items():
        (m, s), done = spread(recs), [x for x in summaries.get(label, []) if x is not None]
        r = rows[label] = dict(mean=m, std=s, runs=len(recs), seconds=[x["seconds"] for x in done],
                               long=spread(long[label]) if long.get(label) else None,
                               value_error=None, correlation=None)
        minutes = f"{np.mean(r['seconds']) / 60:.1f}" if done else "-"
        lines.append(md_row(label, len(recs), "training seeds" if len(recs) > 1 else
                            "evaluation seeds", pm(m, s), *(pm(m["bins"][b], s["bins"][b])
                                                             for b in BINS),
                            pm(*r["long"]) if r["long"] else "-", minutes))
        if label not in summaries:  # No Training, SFT: no buffers
            continue
        ve = {k: {b: known([x["value_error_by_kernel"][k][b] for x in done]) for b in VE_RANGES}
              for k in KERNELS}
        corr = {f: known([x["return_correlation"][f] for x in done])
                for f in ("timestep", "distance")}  # the features t and d
        r["value_error"] = {k: {b: ve[k][b][0] for b in VE_RANGES} for k in KERNELS}
        r["correlation"] = {f: c[0] for f, c in corr.items()}
        cells = []
        for b in VE_RANGES:
            least = min([ve[k][b][0] for k in KERNELS if ve[k][b][0] is not None], default=None)
            cells.append(" / ".join("-" if m is None else f"**{m:.3f}**{s}" if m == least else
                                    f"{m:.3f}{s}" for m, s in (ve[k][b] for k in KERNELS)))
        horizon.append(md_row(label, len(recs), *cells, " / ".join(
            "-" if m is None else f"{m:+.3f}{s}" for m, s in corr.values())))

    def name(row):
        return row if row == "SFT" else row_label(
            dataclasses.replace(cfg, kernel=row[0], reward=row[1]))
    paired = {}
    lines += ["", "Paired differences (points; bootstrap 95 % interval over training seeds, "
              "evaluation seeds and episodes):", "",
              md_row("comparison", "paired runs", "SR", "SPL", "SR, long set"),
              md_row(*["---"] * 5)]
    for a, b in TABLE_PAIRS:
        ours, theirs = (records.get(name(r), []) for r in (a, b))
        ours_far, theirs_far = (long.get(name(r), []) for r in (a, b))
        if b == "SFT":  # one start for every run
            theirs, theirs_far = theirs * len(ours), theirs_far * len(ours)
        n = min(len(ours), len(theirs))
        if n == 0:
            continue
        comparison = f"{name(a)} - {name(b)}"
        # seeded by its name: a pair's interval is the same whichever other rows exist
        rng = np.random.default_rng([cfg.seed, zlib.crc32(comparison.encode())])
        p = paired[comparison] = dict(runs=n)
        for key, column, pair in (("sr", "success", (ours, theirs)), ("spl", "spl", (ours, theirs)),
                                  ("sr_long", "success", (ours_far, theirs_far))):
            p[key] = None  # a row not scored on the long-horizon set
            if min(map(len, pair)) >= n:  # (runs, evaluation seeds, episodes) of each row
                x, y = (np.array([[ep[column] for ep in r["per_episode"]] for r in rs[:n]])
                        for rs in pair)
                p[key] = [100 * d for d in paired_difference(x, y, rng)]
        lines.append(md_row(comparison, n, *(f"{p[k][0]:+.1f} [{p[k][1]:+.1f}, {p[k][2]:+.1f}]"
                                             if p[k] else "-" for k in ("sr", "spl", "sr_long"))))
    return rows, paired, "\n".join(lines + horizon) + "\n"


def stage_table(cfg, device):
    """The paper's Table IV from the run folder's sft.pt, RL rows over training seeds; resumable
    run by run (a whole run is not redone), table.md holding the runs done so far."""
    t0 = time.time()
    sft_path = os.path.join(cfg.out, "sft.pt")
    path = os.path.join(cfg.out, "table.md")
    make_sft = make_command(sft_path)
    sft, ck = load_checkpoint(sft_path, device, make_sft)
    if ck.get("interrupted"):
        sys.exit(f"error: {sft_path} is from an interrupted run; finish it first: {make_sft}")
    try:  # the No Training row: the untrained policy sft.pt began from, rebuilt
        untrained = fresh_policy(Config(**ck["config"]), device, sft.encoder)
    except TypeError:  # options this code does not know
        untrained = None
    if untrained is None or digest(untrained.state_dict()) != ck.get("start"):
        sys.exit(f"error: the untrained policy {sft_path} began from cannot be rebuilt (made by "
                 f"other code or options); make it anew: {make_sft}")
    start = digest(sft.state_dict())                  # where every RL run begins
    far = dataclasses.replace(cfg, eval_set="long")  # No Training is not scored on it
    records = {"No Training": [recorded_eval(untrained, os.path.join(cfg.out, "untrained"), cfg)],
               "SFT": [recorded_eval(sft, sft_path[:-3], cfg)]}
    long = {"SFT": [recorded_eval(sft, sft_path[:-3], far)]}
    summaries = {}  # each RL row's runs' summary lines, from their metrics files

    def write():
        rows, paired, md = table_report(records, summaries, cfg, long)
        save_atomic(path, lambda f: f.write(md.encode()))
        return rows, paired, md
    rows, paired, md = write()
    pairs = [TABLE_RUNS[i:i + 2] for i in range(0, len(TABLE_RUNS), 2)]
    runs = [(r, k) for pair in pairs for k in range(cfg.train_seeds) for r in pair]
    for i, ((kernel, reward), k) in enumerate(runs):
        c = dataclasses.replace(cfg, stage="rl", seed=k, kernel=kernel, reward=reward)
        stem = os.path.join(cfg.out, run_name(c))
        print(f"[table] run {i + 1}/{len(runs)}: {row_label(c)}, training seed {k}", flush=True)
        if not (run_is_complete(stem + ".pt", c, start) and run_summary(stem)):
            stage_rl(c, device)  # a run without its summary line was cut off in its evaluation
        summaries.setdefault(row_label(c), []).append(run_summary(stem))
        remake = f"python longnav.py --stage table --out {cfg.out}"
        policy = load_checkpoint(stem + ".pt", device, remake)[0]
        records.setdefault(row_label(c), []).append(recorded_eval(policy, stem, cfg))
        long.setdefault(row_label(c), []).append(recorded_eval(policy, stem, far))
        rows, paired, md = write()
    print("\n" + md + f"table: {path}")
    return finish("table", dict(rows=rows, paired=paired, table=path,
                                seconds=round(time.time() - t0, 1)))


# ---------------------------------------------------------------- the kernels on an offline buffer
# Sec. V's value-error analysis: a checkpoint's rollouts of training houses, recorded once, as one
# buffer of BUFFER trajectories, and on it every kernel's leave-one-out baseline (Eq. 4) for each
# gamma and reward: its mean |G - V| (VE) and R^2, over all steps and in Tab. Horizon's two bins.
# Those bins are episodes (oracle horizon to 200 steps, beyond), as the paper's SR columns; the
# value errors an RL run records (value_error) split steps at t = 200 instead.
KERNEL_GAMMAS, HORIZONS = (0.9, 0.95, 0.99), ("all", "<=200", ">200")


def r_squared(G, V):
    """The share of the returns' variance the baseline predicts: 1 - mean (G - V)^2 / Var(G)."""
    g, v = np.concatenate(G), np.concatenate(V)
    return float(1 - np.mean((g - v) ** 2) / g.var()) if g.var() > 0 else 0.0


def offline_buffer(policy, cfg):
    """BUFFER rollouts of training episodes in groups of group_size at RL's step budget (each rank
    its share), cached in the run folder under a key of the weights, code and settings."""
    code = WORLD_CODE + (episode, greedy_action, NavEnv, look, Encoder, kept_first, Pruner,
                         KVCache, rope, Block, Policy, sample, rollout, training_episodes,
                         offline_buffer)
    key = cache_key(code, WORLD_CONSTANTS + ("RL_STEPS", "BUFFER", "TRAIN_SEEDS", "ROLLOUT_BATCH"),
                    digest(policy.state_dict()), cfg.seed, cfg.group_size, cfg.delta)
    path = os.path.join(cfg.out, f"buffer-{key}.json")
    with contextlib.suppress(OSError, ValueError), open(path) as f:
        return json.load(f)
    rng = np.random.default_rng(cfg.seed)
    seeds = np.concatenate([training_episodes(rng, cfg.group_size)
                            for _ in range(-(-BUFFER // ROLLOUT_BATCH))])[:BUFFER].tolist()
    mine = my_share(list(range(BUFFER)))
    # keyed as an RL update 0 would be (an evaluation's keys are pairs)
    trajs = rollout(policy, [seeds[i] for i in mine], [(cfg.seed, 0, i) for i in mine], RL_STEPS,
                    cfg.delta, rows=32, label="offline buffer")
    buf = [{k: t[k].tolist() if k in ("actions", "rewards", "dist") else int(t[k])
            for k in ("seed", "actions", "rewards", "dist", "success", "oracle")}
           for t in gather_ranks(trajs)]
    save_atomic(path, lambda f: f.write(json.dumps(buf).encode()))
    return buf


def kernel_analysis(buf, sigma):
    """(VE, R^2) of each baseline by (reward, gamma, baseline, horizon); and for Fig. 5 the dense
    returns G and each baseline's V at the paper's gamma 0.95. The baselines, all leave-one-out
    (Eq. 4): the timestep kernel over SIGMA_GRID (sigma = inf: the constant kernel, not
    REINFORCE++'s, which keeps the trajectory itself in its mean), per-traj, distance at sigma."""
    kernels = [("timestep", s) for s in SIGMA_GRID[:-1]] + [
        ("constant", 0), ("trajectory", 0), ("distance", sigma)]
    lens = [len(b["actions"]) for b in buf]
    # f and K depend on the kernel alone, not on the reward or gamma: tabulated once
    features = {kernel_name(*k): kernel_features(*k, lens, [b["seed"] for b in buf],
                                                 [b["dist"] for b in buf]) for k in kernels}
    far = np.array([horizon_bin(b["oracle"]) == ">200" for b in buf])
    figures, fig5 = {}, {}
    for reward in ("dense", "sparse"):
        rewards = [b["rewards"] if reward == "dense" else outcome_rewards(b) for b in buf]
        for gamma in KERNEL_GAMMAS:
            G = [discounted_returns(np.asarray(r, float), gamma) for r in rewards]   # Eq. (3)
            for name, (feat, K) in features.items():
                V = baseline(G, feat, K, len(G))                                      # Eq. (4)
                for part, pick in zip(HORIZONS, (np.ones_like(far), ~far, far)):
                    g, v = [x for x, p in zip(G, pick) if p], [x for x, p in zip(V, pick) if p]
                    err = value_error(g, v)["all"].mean() if g else np.nan
                    r2 = r_squared(g, v) if g else np.nan
                    figures[reward, gamma, name, part] = float(err), r2
                if reward == "dense" and gamma == 0.95:
                    fig5[name] = G, V
    return list(features), figures, fig5


def by_step(xs, k=10, least=16):
    """Trajectories' per-step values averaged over the trajectories at each t, then over blocks of
    k steps, up to the last t that at least `least` trajectories reach: (t, mean)."""
    t = np.concatenate([np.arange(len(x)) for x in xs])
    n = np.bincount(t)  # trajectories still going at t: never rising
    T = max(int((n >= least).sum()), 1)
    return binned(np.arange(T, dtype=float), np.bincount(t, np.concatenate(xs))[:T] / n[:T], k)


def stage_kernels(cfg, device):
    """Sec. V's value-error analysis of a checkpoint (default sft.pt) on one offline buffer:
    kernels.md (each baseline's VE and R^2 by reward, gamma and horizon), R^2 as a heat map, and
    the paper's Fig. 5 (the returns against t with two baselines; |G - V| by t)."""
    path = cfg.checkpoint or os.path.join(cfg.out, "sft.pt")
    buf = offline_buffer(load_checkpoint(path, device, make_command(path))[0], cfg)
    names, figures, fig5 = kernel_analysis(buf, cfg.sigma)
    rows = [(reward, gamma) for reward in ("dense", "sparse") for gamma in KERNEL_GAMMAS]
    far = sum(horizon_bin(b["oracle"]) == ">200" for b in buf)
    md = [f"The baselines of {path}'s {len(buf)} rollouts of training houses as one buffer ({far} "
          f"beyond 200 steps): VE, the mean of |G - V|, and R^2 = 1 - mean (G - V)^2 / Var(G) in "
          f"%; in all episodes, and in those of oracle horizon to 200 steps and beyond.", "",
          md_row("reward", "gamma", "baseline", *(f"{h}: VE / R^2" for h in HORIZONS)),
          md_row(*["---"] * 6)]
    md += [md_row(r, f"{g:g}", n, *(f"{e:.3f} / {100 * r2:.1f}" for e, r2 in (
        figures[r, g, n, h] for h in HORIZONS))) for r, g in rows for n in names]
    md = "\n".join(md) + "\n"
    save_atomic(os.path.join(cfg.out, "kernels.md"), lambda f: f.write(md.encode()))
    words = [n.replace("sigma=", "").replace("per-traj", "per-trajectory") for n in names]
    heat = heat_map("r2 %: the share of var(g) each leave-one-out baseline predicts, all steps "
                    "(blue: most, red: worse than the mean)", [f"{r}, {g:g}" for r, g in rows],
                    words, [[100 * figures[r, g, n, "all"][1] for n in names] for r, g in rows],
                    "reward, gamma", "timestep kernel by sigma (inf: constant), then "
                    "per-trajectory, distance")
    G = fig5["sigma=30"][0]
    t = np.concatenate([np.arange(len(g)) for g in G])
    pick = np.random.default_rng(0).random(len(t)) < 0.05
    a = plot("(a) returns and two baselines", [
        ("g_t, 5 % of steps", t[pick], np.concatenate(G)[pick], 1),
        *((f"v_t, {n}, mean by t", *by_step(fig5[n][1]), 0) for n in ("sigma=30", "sigma=inf"))],
        "t", "g, v")
    # (b) falls from t = 330: the 350-step budget truncates the returns of the rollouts still going
    b = plot("(b) value error by t", [
        (n, *by_step([np.abs(g - v) for g, v in zip(*fig5[n])]), 0)
        for n in ("sigma=30", "sigma=inf", "per-traj", kernel_name("distance", cfg.sigma))], "t",
        "mean abs(g - v)")
    fig = framed(beside(a, b), f"fig. 5: dense reward, gamma = 0.95, buffer of {len(buf)} "
                               f"rollouts of {os.path.basename(path)}")
    pictures = {k: os.path.join(cfg.out, f"kernels-{k}.png") for k in ("heatmap", "fig5")}
    write_png(pictures["heatmap"], heat)
    write_png(pictures["fig5"], fig)
    print(md + f"table: {os.path.join(cfg.out, 'kernels.md')}; pictures: "
          + ", ".join(pictures.values()))
    r2 = {f"{r} {g:g}": {n: figures[r, g, n, "all"][1] for n in names} for r, g in rows}
    return finish("kernels", dict(checkpoint=path, rollouts=len(buf), beyond_200=far, r2=r2,
                                  **pictures))


# ---------------------------------------------------------------- pictures
def write_png(path, img):
    """RGB uint8 (H, W, 3) to PNG with zlib and struct only."""
    h, w, _ = img.shape
    raw = b"".join(b"\x00" + img[y].tobytes() for y in range(h))

    def chunk(tag, data):
        return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data))
    png = (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))
           + chunk(b"IDAT", zlib.compress(raw, 9)) + chunk(b"IEND", b""))
    save_atomic(path, lambda f: f.write(png))


def draw_map(house, path, cat, px=20):
    """Top-down picture: rooms tinted by type, walls, objects (targets ringed white in black), the
    path walked (blue to red), start (black disc) and end (white disc), a 2 m scale bar."""
    img = np.zeros((int(house.size[1] * px), int(house.size[0] * px), 3))
    ys, xs = (np.mgrid[0:img.shape[0], 0:img.shape[1]] + 0.5) / px
    for r, t in enumerate(house.types):
        x0, y0 = (r % house.cols) * ROOM_M, (r // house.cols) * ROOM_M
        room = (xs >= x0) & (xs < x0 + ROOM_M) & (ys >= y0) & (ys < y0 + ROOM_M)
        img[room] = TINTS[t]
    cats = [None] * len(house.walls) + [o.cat for o in house.objects]  # None: a wall
    for (x, y, hx, hy), r, c in zip(*house.boxes, cats):
        d = np.hypot(np.maximum(np.abs(xs - x) - hx, 0), np.maximum(np.abs(ys - y) - hy, 0)) - r
        if c == cat:  # a ring that stands out whatever the target's colour and its neighbours'
            img[(d <= 0.35) & (d > 0)] = 0
            img[(d <= 0.25) & (d > 0)] = 255
        img[d <= 0] = 30 if c is None else OBJECTS[c][0]
    for k, (x, y) in enumerate(path):
        img[np.hypot(xs - x, ys - y) < 0.07] = walked(k / max(len(path) - 1, 1))
    for (x, y), c in ((path[0], 0), (path[-1], 255)):
        img[np.hypot(xs - x, ys - y) < AGENT_R] = c
    img = np.clip(img[::-1], 0, 255).astype(np.uint8)                            # y up
    img[-12:-8, 10:10 + 2 * px] = 0
    draw_text(img, 10, img.shape[0] - 24, "2 m")
    return img


TINTS = {t: 0.45 * np.array(c[0]) + 120 for t, c in ROOM_TYPES.items()}  # the map's: walls', paler


def walked(f):
    """The colour of a path's point a fraction f along it: blue to red."""
    g = 60 + 195 * f
    return g, 30, 255 - g


# a 3 x 5 pixel font for the plots' labels: each glyph's rows, 3 bits each, top row first
FONT = dict(zip("0123456789abcdefghijklmnopqrstuvwxyz.-%()=,/:<>+_ ", [
    31599, 11415, 29671, 29647, 23497, 31183, 31215, 29330, 31727, 31695, 11245, 27566, 14627,
    27502, 31143, 31140, 14699, 23533, 29847, 4714, 23469, 18727, 24557, 27501, 11114, 27556,
    11123, 27565, 14478, 29842, 23407, 23402, 23549, 23213, 23186, 29351, 2, 448, 21157, 5265,
    17556, 3640, 20, 4772, 1040, 5393, 17492, 1488, 7, 0]))
COLOURS = [(31, 119, 180), (214, 39, 40), (44, 160, 44), (148, 103, 189), (255, 127, 14),
           (23, 190, 207)]


def draw_text(img, x, y, text, colour=(0, 0, 0), s=2):
    """Write text with its top-left corner at pixel (x, y), each font pixel s x s (a character
    FONT lacks is a space)."""
    for k, ch in enumerate(text.lower()):
        for i in range(15):
            if FONT.get(ch, 0) >> (14 - i) & 1:
                r, c = y + s * (i // 3), x + s * (4 * k + i % 3)
                img[r:r + s, c:c + s] = colour


def framed(img, title="", legend=()):
    """Every picture's frame: img with a title above and a legend below, outside the data; legend
    items (label, colour) as boxed swatches, wrapped at img's width."""
    spots, x, y = [], 8, 4
    for label, c in legend:
        if x > 8 and x + 24 + 8 * len(label) > img.shape[1]:
            x, y = 8, y + 16
        spots.append((x, y, label, c))
        x += 32 + 8 * len(label)
    below = np.full((y + 16 if legend else 0, img.shape[1], 3), 255, np.uint8)
    for x, y, label, c in spots:
        below[y:y + 12, x:x + 14] = 0
        below[y + 2:y + 10, x + 2:x + 12] = c
        draw_text(below, x + 20, y + 1, label)
    lines = textwrap.wrap(title, img.shape[1] // 8 - 2)
    top = np.full((14 * len(lines) + 8 if title else 0, img.shape[1], 3), 255, np.uint8)
    for k, line in enumerate(lines):
        draw_text(top, 8, 6 + 14 * k, line)
    return np.concatenate([top, img, below])


def beside(*imgs, gap=12, bottom=False):
    """Pictures side by side on white, gap pixels apart, top-aligned (or bottom-aligned)."""
    h = max(i.shape[0] for i in imgs)
    cols = [np.pad(i, ((h - i.shape[0], 0) if bottom else (0, h - i.shape[0]), (0, gap), (0, 0)),
                   constant_values=255) for i in imgs]
    return np.concatenate(cols, 1)[:, :-gap]


def plot(title, series, xlabel, ylabel, w=420, h=300):
    """One panel: series of (label, xs, ys, marker), lines (marker 0) or squares of half-width
    marker in the colour of the line before (before any: the last colour); the y axis from 0 (or
    the data's minimum below it) to the maximum, ticks at the ends and middle; the legend below."""
    img = np.full((h, w, 3), 255, np.uint8)
    x0, x1, y0, y1 = 56, w - 12, 22, h - 34                    # the plot box, in pixels
    xs = np.concatenate([s[1] for s in series]).astype(float)
    ys = np.concatenate([s[2] for s in series]).astype(float)
    xa, xb = xs.min(), xs.max() + (xs.max() == xs.min())       # a flat range: one unit wide
    ya = min(ys.min(), 0.0)
    yb = ys.max() + (ys.max() == ya)

    def px(x):
        return x0 + (np.asarray(x, float) - xa) / (xb - xa) * (x1 - x0)

    def py(y):
        return y1 - (np.asarray(y, float) - ya) / (yb - ya) * (y1 - y0)
    img[y0:y1 + 1, [x0, x1]] = 0
    img[[y0, y1], x0:x1 + 1] = 0
    for v in (xa, (xa + xb) / 2, xb):
        img[y1:y1 + 5, int(px(v))] = 0
        tick = f"{v:.4g}"
        draw_text(img, min(int(px(v)) - 4 * len(tick), w - 8 * len(tick)), y1 + 8, tick)
    for v in (ya, (ya + yb) / 2, yb):
        img[int(py(v)), x0 - 5:x0] = 0
        draw_text(img, x0 - 8 - 8 * len(f"{v:.3g}"), int(py(v)) - 5, f"{v:.3g}")
    draw_text(img, 8, 4, ylabel)
    draw_text(img, (x0 + x1) // 2 - 4 * len(xlabel), h - 13, xlabel)
    lines, legend = -1, []
    for label, sx, sy, marker in series:
        lines += not marker
        c = COLOURS[lines % len(COLOURS)]
        u, v = px(sx), py(sy)
        legend.append((label, c))
        if marker:
            for a, b in zip(u.astype(int), v.astype(int)):
                img[b - marker:b + marker + 1, a - marker:a + marker + 1] = c
        else:  # a line through the points, a dot every pixel along each segment
            n = np.maximum(np.abs(np.diff(u)), np.abs(np.diff(v))).astype(int) + 1
            a = np.concatenate([np.linspace(p, q, m) for p, q, m in zip(u[:-1], u[1:], n)] or [u])
            b = np.concatenate([np.linspace(p, q, m) for p, q, m in zip(v[:-1], v[1:], n)] or [v])
            for r in (-1, 0, 1):
                img[np.clip(b.round().astype(int) + r, y0, y1), a.round().astype(int)] = c
    return framed(img, title, legend)


def heat_map(title, rows, cols, values, rows_name, cols_name, ch=22):
    """A grid of labelled cells, each with its value, coloured from white (0) to blue (the largest)
    and to red at as far below 0; rows_name over the row labels, cols_name over the columns."""
    left, top = 16 + 8 * max(map(len, rows + [rows_name])), 40
    top_value = max(np.max(values), 1e-9)
    lefts = left + np.cumsum([0] + [max(56, 8 * len(c) + 8) for c in cols])
    img = np.full((top + ch * len(rows) + 8, lefts[-1] + 8, 3), 255, np.uint8)
    draw_text(img, 8, top - 16, rows_name)
    draw_text(img, left, 4, cols_name)
    for j, c in enumerate(cols):
        draw_text(img, lefts[j] + 4, top - 16, c)
    for i, (r, vs) in enumerate(zip(rows, values)):
        y = top + ch * i
        draw_text(img, 8, y + 6, r)
        for j, v in enumerate(vs):
            w = float(np.clip(v / top_value, -1, 1))
            img[y:y + ch - 2, lefts[j]:lefts[j + 1] - 2] = 255 - abs(w) * np.array(
                (224, 136, 75) if w > 0 else (40, 200, 200))
            ink = (255,) * 3 if w > 0.6 else (0,) * 3
            draw_text(img, lefts[j] + 6, y + 6, f"{v:.1f}", ink)
    return framed(img, title)


def binned(xs, ys, k):
    """Means of consecutive blocks of k points (the last may be shorter)."""
    cut = np.arange(0, len(xs), k)
    n = np.diff(np.r_[cut, len(xs)])
    return np.add.reduceat(xs, cut) / n, np.add.reduceat(ys, cut) / n


def learning_curves(out):
    """curves.png from the run folder's metrics: imitation loss by step; per RL run, rollout SR
    (lines) and held-out SR (squares) by episode; each kernel's value error by update (the
    timestep run's buffers where there is one); the sigma each --sigma auto run chose."""
    def read(f):  # the file's records; a line torn by a kill is skipped
        with contextlib.suppress(OSError), open(os.path.join(out, f)) as lines:
            for line in lines:
                with contextlib.suppress(ValueError):
                    yield json.loads(line)
    sr, ve, auto = [], [], []
    steps = np.array([(r["step"], r["loss"]) for r in read("sft.jsonl") if "step" in r], float)
    panels = [plot("imitation (sft)", [("loss, 50-step means", *binned(*steps.T, 50), 0)], "step",
                   "loss")] if len(steps) else []
    for f in sorted(f for f in os.listdir(out) if f.startswith("rl-") and f.endswith(".jsonl")):
        name, recs = f[3:-6], list(read(f))
        ups = [r for r in recs if "update" in r]
        if not ups:
            continue
        x, y = np.array([(r["episodes"], r["sr"]) for r in ups], float).T
        sr.append((name + " rollouts", *binned(x, y, 25), 0))
        end = next((r for r in recs if r.get("stage") == "rl"), None)  # its summary line
        if end:  # held-out SR before, at each --eval-every, after
            held = [(0, end["before"]["sr"])] + [(e["update"] * ROLLOUT_BATCH, e["sr"])
                                                  for e in end["evals"]]
            held.append((end["episodes"], end["after"]["sr"]))
            sr.append((name + " held-out", *np.array(held).T, 3))
        chosen = [(r["update"], math.log10(min(float(r["sigma"]), 1e3))) for r in ups
                  if "sigma" in r]
        if chosen:  # --sigma auto
            auto.append((name, *np.array(chosen).T, 0))
        if not ve or name.startswith("timestep"):
            ve_run, u = name, np.array([r["update"] for r in ups], float)
            ve = [(k, *binned(u, np.array([r["ve_by_kernel"][k]["all"] for r in ups]), 10), 0)
                  for k in ups[0]["ve_by_kernel"]]
    if sr:
        panels += [plot("rl: success rate", sr, "training episodes", "sr %"),
                   plot(f"rl: value error, {ve_run} buffers", ve, "update", "mean abs(g - v)")]
    if auto:
        panels.append(plot("rl --sigma auto", auto, "update", "log10 sigma (3: inf)"))
    if not panels:
        return None
    path = os.path.join(out, "curves.png")
    write_png(path, beside(*panels))
    return path


def walk(seed, actions):
    """Replay actions in episode seed: the frames seen before each action, the positions walked."""
    env = NavEnv()
    obs, _ = env.reset(seed)
    frames, path = [obs["rgb"]], [env.body.pos]
    for a in actions:
        obs, *_ = env.step(int(a))
        frames.append(obs["rgb"])
        path.append(env.body.pos)
    return frames[:len(actions)], path


def tile(frames, k=16, per_row=4):
    """k of the frames, evenly spaced, 3x enlarged with a white margin, per_row a row."""
    pick = np.linspace(0, len(frames) - 1, min(k, len(frames))).round().astype(int)
    tiles = [np.pad(frames[i].repeat(3, 0).repeat(3, 1), ((2, 2), (2, 2), (0, 0)),
                    constant_values=255) for i in pick]
    tiles += [np.full_like(tiles[0], 255)] * (-len(tiles) % per_row)
    rows = [np.concatenate(tiles[r:r + per_row], 1) for r in range(0, len(tiles), per_row)]
    return np.concatenate(rows, 0)


def stage_show(cfg, device):
    """Pictures of episode cfg.seed: the demonstrator's walk, and beside it the newest checkpoint's
    where there is one; what each saw; the run folder's learning curves."""
    d = demonstrate(cfg.seed)
    h, _, category, *_ = episode(cfg.seed)
    summary = dict(seed=cfg.seed, category=category, success=d["success"],
                   steps=len(d["actions"]), spl=d["spl"], oracle_horizon=d["oracle"])
    walks = {"demonstrator": (d, d["path"], d["frames"], "views")}  # who: what, where, what seen
    ck = newest_checkpoint(cfg.out)
    if os.path.exists(ck):
        policy = load_checkpoint(ck, device, make_command(ck))[0]
        ep = rollout(policy, [cfg.seed], [(cfg.seed, cfg.seed)], EVAL_STEPS, cfg.delta, rows=1)[0]
        frames, path = walk(cfg.seed, ep["actions"])
        walks[f"policy {os.path.basename(ck)}"] = (ep, path, frames, "policy_views")
        summary.update(policy=ck, policy_success=bool(ep["success"]), policy_steps=int(ep["steps"]))
    else:
        print(f"no checkpoint in {cfg.out}: the demonstrator alone (--stage sft makes sft.pt)")
    print(f"episode {cfg.seed}: find a {category} in a {h.rows}x{h.cols} house; oracle horizon "
          f"{d['oracle']} ({horizon_bin(d['oracle'])})")
    legend = [(t, TINTS[t]) for t in dict.fromkeys(h.types)] + [
        (f"target {category}: ringed", (255,) * 3), ("start", (0,) * 3), ("end", (255,) * 3),
        ("first steps", walked(0)), ("last steps", walked(1))]
    maps = []
    for who, (e, path, frames, key) in walks.items():
        print(f"{who}: {'success' if e['success'] else 'failure'} in {len(path) - 1} steps, SPL "
              f"{e['spl']:.2f}")
        maps.append(framed(draw_map(h, path, category), f"{who.split()[0]}: "
                           f"{'success' if e['success'] else 'failure'}, {len(path) - 1} steps"))
        summary[key] = os.path.join(cfg.out, f"show-{cfg.seed}-{key.replace('_', '-')}.png")
        write_png(summary[key], tile(frames))
    summary["map"] = os.path.join(cfg.out, f"show-{cfg.seed}-map.png")
    write_png(summary["map"], framed(beside(*maps, bottom=True),  # the maps level
                                     f"episode {cfg.seed}: find a {category}", legend))
    summary["curves"] = learning_curves(cfg.out)
    print(f"pictures: the map {summary['map']}, what each saw (16 frames) "
          + ", ".join(summary[w[3]] for w in walks.values())
          + (f", learning curves {summary['curves']}" if summary["curves"] else ""))
    return finish("show", summary)


# ---------------------------------------------------------------- the bench
# The bench's sizes: seconds each env loop runs, the turns latency is read at, the demonstrations
# pruning is measured on (the tests run it smaller)
BENCH_SECONDS, BENCH_TURNS, BENCH_DEMOS = 5.0, (50, 100, 200, 400), 10


@torch.no_grad()
def stage_bench(cfg, device):
    """Env steps/s (one env; ROLLOUT_BATCH stepped together, one render), policy ms/step with and
    without the KV cache by turn (batch 1, real frames), visual tokens pruning keeps."""
    rng = np.random.default_rng(cfg.seed)
    moves = np.array([FORWARD, FORWARD, LEFT, RIGHT])
    sps = {}
    for rows in (1, ROLLOUT_BATCH):
        envs = [NavEnv() for _ in range(rows)]
        for i, env in enumerate(envs):  # the houses built before the clock starts
            env.reset(TRAIN_SEEDS + i)
        n, t0 = 0, time.time()
        while time.time() - t0 < BENCH_SECONDS:
            for i, env in enumerate(envs):
                if env.done:  # a new house every EVAL_STEPS
                    env.reset(TRAIN_SEEDS + rows + n + i)
                env.move(int(moves[rng.integers(4)]))  # random moves, never STOP
            look(envs)
            n += rows
        sps[rows] = round(n / (time.time() - t0))
    ck = os.path.join(cfg.out, "sft.pt")
    policy = (load_checkpoint(ck, device, make_command(ck))[0] if os.path.exists(ck) else
              Policy(cfg.d_model, cfg.layers, cfg.heads, cfg.strips).to(device)).eval()
    T = BENCH_TURNS[-1] + 1
    x = policy.encode(np.stack(walk(TRAIN_SEEDS + 1, moves[rng.integers(4, size=T)])[0]))
    live, ms = torch.ones(1, dtype=torch.bool, device=device), np.zeros((3, T))
    for rep in range(3):  # timed by hand: a cached step's cost grows with the steps before it
        cache, pruner = policy.new_cache(1, T), Pruner(1, cfg.delta, T, policy.P, device)
        for t in range(T):
            s, prev = time.perf_counter(), torch.tensor([FORWARD if t else START], device=device)
            policy.step(cache, x[t:t + 1], prev, torch.tensor([t], device=device),
                        pruner(x[t:t + 1], live), torch.zeros_like(prev), live)
            ms[rep, t] = 1e3 * (time.perf_counter() - s)
    kv = {k: round(float(np.median(ms[:, max(k - 9, 0):k + 1])), 2) for k in BENCH_TURNS}
    nocache = {}
    for k in BENCH_TURNS:  # every step re-reads the whole history: what the cache saves
        f, took = x[:k + 1].cpu().numpy(), []
        for _ in range(3):
            s = time.perf_counter()
            policy([dict(feats=f, actions=np.ones(k + 1, int), keep=prune_masks([f], cfg.delta)[0],
                         cat=0)])
            took.append(1e3 * (time.perf_counter() - s))
        nocache[k] = round(float(np.median(took)), 2)
    demos = attach_features(policy, [demonstrate(TRAIN_SEEDS + k) for k in range(BENCH_DEMOS)],
                            cfg.delta)
    kept = {d: float(np.mean(np.concatenate([m[1:].ravel() for m in prune_masks(
        [e["feats"] for e in demos], d)]))) for d in sorted({1.0, cfg.delta, 0.99}, reverse=True)}
    summary = dict(env_steps_per_s=sps, kv_step_ms=kv, nocache_step_ms=nocache,
                   kept_after_first_frame=kept, device=str(device), threads=torch.get_num_threads())
    print("\n".join(f"{k}: {v}" for k, v in summary.items()))
    return finish("bench", summary)


# ---------------------------------------------------------------- the CLI
# --smoke: sft, rl, eval and show small enough for a class (the table takes its RL sizes too)
SMOKE = dict(demos=60, views=2000, pretrain_steps=200, sft_steps=400, episodes=64, eval_episodes=20)


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    def _get_help_string(self, action):  # an empty default is no default worth printing
        return action.help if action.default == "" else super()._get_help_string(action)


def parse_args(argv=None):
    argv = sys.argv[1:] if argv is None else argv
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], allow_abbrev=False,
                                formatter_class=HelpFormatter)  # whole names: the note reads them
    pre = argparse.ArgumentParser(add_help=False, allow_abbrev=False)  # --stage X --help: X's own
    pre.add_argument("--stage")
    stage = pre.parse_known_args(argv)[0].stage
    p.add_argument("--smoke", action="store_true", help="sft, rl, eval, show small enough for a "
                   "class (fewer demonstrations, views, steps, episodes: SMOKE), into runs/smoke")
    fields, groups = dataclasses.fields(Config), {}
    flag = {f.name: "--" + f.name.replace("_", "-") for f in fields}
    for f in fields:  # grouped by the stages that read them
        m = f.metadata
        title = "every stage" if m["stages"] == STAGES else ", ".join(m["stages"])
        if title not in groups:
            groups[title] = p.add_argument_group(f"options of {title}")
        groups[title].add_argument(flag[f.name], type=m["parse"], default=f.default,
                                   choices=m["choices"], help=m["help"]
                                   if stage in m["stages"] + (None,) else argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.smoke:  # the preset's values where the command line gives none
        p.set_defaults(out="runs/smoke", **SMOKE)
        args = p.parse_args(argv)
    del args.smoke
    cfg = Config(**vars(args))
    given = {a.split("=")[0] for a in argv}
    unread = [flag[f.name] for f in fields
              if flag[f.name] in given and cfg.stage not in f.metadata["stages"]]
    if unread and os.environ.get("RANK", "0") == "0":  # under torchrun, rank 0 alone says so
        print(f"note: --stage {cfg.stage} does not read {', '.join(unread)}")
    for f in fields:  # one clear line, never a traceback
        v, lo, hi = getattr(cfg, f.name), f.metadata["lo"], f.metadata["hi"]
        if isinstance(v, float) and not math.isfinite(v):
            p.error(f"{flag[f.name]} {v} must be a finite number")
        if v != "auto" and (lo is not None and v < lo or hi is not None and v > hi):  # auto: sigma
            p.error(f"{flag[f.name]} {v} is out of range [{lo}, {hi if hi is not None else 'inf'}]")
    if cfg.sigma == "auto" and (cfg.kernel not in GAUSSIAN or cfg.stage in ("table", "kernels")):
        p.error("--sigma auto chooses the bandwidth of an rl run's Gaussian kernel (--kernel "
                "timestep or distance); the table's and kernels' rows take a number")
    if cfg.eval_set == "long" and cfg.stage != "eval":
        p.error("--eval-set long is for --stage eval (the table scores both sets itself)")
    if cfg.d_model % cfg.heads or (cfg.d_model // cfg.heads) % 2:
        p.error(f"--d-model {cfg.d_model} must be divisible by --heads {cfg.heads} into heads of "
                f"an even width (RoPE turns pairs of channels)")
    if IMG_W % cfg.strips or (IMG_W // cfg.strips) % 4:
        p.error(f"--strips {cfg.strips} must cut the {IMG_W} columns into strips of a multiple of "
                f"4 columns (the encoder's 4 x 4 patches): 1, 2, 4, 8 or 16")
    if cfg.stage == "sft" and cfg.ranks > cfg.batch:
        p.error(f"--ranks {cfg.ranks} needs --batch of at least as many trajectories "
                f"(got {cfg.batch})")
    return cfg


def pick_device(name):
    if name == "cuda" and not torch.cuda.is_available():
        sys.exit("error: --device cuda asked for, but torch sees no CUDA device")
    use_cuda = name == "cuda" or (name == "auto" and torch.cuda.is_available())
    return torch.device("cuda" if use_cuda else "cpu")


def gpu_a_rank(device, n):
    """On CUDA each rank needs a GPU of its own (NCCL refuses two ranks on one)."""
    if device.type == "cuda" and n > torch.cuda.device_count():
        sys.exit(f"error: {n} ranks on CUDA need a GPU each; torch sees "
                 f"{torch.cuda.device_count()} (--ranks sets how many)")


def run_stage(cfg, device):
    stages = {"show": stage_show, "bench": stage_bench, "sft": stage_sft, "rl": stage_rl,
              "eval": stage_eval, "table": stage_table, "kernels": stage_kernels}
    try:
        return stages[cfg.stage](cfg, device)
    except KeyboardInterrupt:  # outside a training loop (which saves its checkpoint itself)
        sys.exit("\ninterrupted: what was finished is saved (caches and checkpoints are written "
                 "whole or not at all)")


def main(argv=None):
    cfg = parse_args(argv)
    device = pick_device(cfg.device)
    try:  # an unusable run folder is one clear line now, not a traceback at the first write
        os.makedirs(cfg.out, exist_ok=True)
        probe = os.path.join(cfg.out, f".write-test{os.getpid()}")  # one a rank under torchrun
        open(probe, "w").close()
        os.remove(probe)
    except OSError as e:
        sys.exit(f"error: cannot write to the run folder --out {cfg.out} ({e.strerror})")
    # the ranks split an update's trajectories: a PPO minibatch, or sft's --batch
    most = min(PPO_BATCH, cfg.batch) if cfg.stage == "sft" else PPO_BATCH
    if "WORLD_SIZE" in os.environ:  # started by torchrun, one process a rank
        world_size = int(os.environ["WORLD_SIZE"])
        if not 1 <= world_size <= most:
            sys.exit(f"error: {world_size} ranks; --stage {cfg.stage} splits {most} trajectories "
                     f"an update (a PPO minibatch; sft: its --batch), so at most that many")
        gpu_a_rank(device, int(os.environ.get("LOCAL_WORLD_SIZE", world_size)))
        return _rank_main(device, run_stage, (cfg, device))  # a rank as launch starts one
    if argv is None:  # as a program: Ctrl-C and SIGTERM both save what training has (the stages;
        catch_interrupts(_interrupt)  # a torchrun rank's own: Ctrl-C alone, see _rank_main)
    n = min(cfg.ranks or (torch.cuda.device_count() if device.type == "cuda" else cores()), most)
    if cfg.stage in TRAINERS and n > 1:
        gpu_a_rank(device, n)
        return launch(run_stage, n, cfg, device, device=device)[0]
    return run_stage(cfg, device)


if __name__ == "__main__":
    main()
