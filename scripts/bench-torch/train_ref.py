#!/usr/bin/env python3
"""PyTorch reference of routerlt's two training workloads, for `routerlt bench train-vs-torch`.

A mirror of the same shapes and the same algorithm, one thread:

- `specialist`: one `Learner::update` of `crates/routerlt-learn/src/specialist/learner.rs` — the TD target from
  the current actor with clipped noise and the Polyak target critics, the twin LayerNorm critics' MSE step, the
  RLT actor loss (−λ_Q·Q_1 + λ_ref·‖â − ã‖² with reference dropout, L_Δ computed for the stats) every
  `critic_updates_per_actor`-th call, Adam, then the Polyak step.
- `vla`: one behaviour-cloning step of `crates/routerlt-learn/src/vla/training.rs` (regression head): the batch
  built from u8 frames (patchify, normalize, one-hot language), the FiLM patch stem, the spatial-softmax keypoint
  stem, the norm-first prefix transformer with the isolated-state mask, the action expert (self-attention over the
  queries, cross-attention to the prefix), the masked horizon-weighted MSE, Adam with per-parameter gradient-norm
  clipping at 1 (burn's `GradientClippingConfig::Norm`).

Attention is written out as burn's `MultiHeadAttention` computes it (matmul, scale, masked fill, softmax, matmul),
not with a fused kernel, so both sides run the same operations.

The Rust side writes the configs as JSON and drives this process over stdin/stdout: each line `WORKLOAD N` runs N
steps and answers one JSON line with the seconds they took, so the two sides alternate inside one run.

torch is not a dependency of the project: `pip install torch` (the CPU wheel from PyPI is enough).
"""

import json
import os
import sys
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import torch  # noqa: E402
import torch.nn as nn  # noqa: E402
import torch.nn.functional as F  # noqa: E402

torch.set_num_threads(1)
torch.set_num_interop_threads(1)


# ---------------------------------------------------------------------------------------------- specialist


class Mlp(nn.Module):
    def __init__(self, inp, hidden, out, layer_norm):
        super().__init__()
        dims = [inp] + hidden + [out]
        self.layers = nn.ModuleList(nn.Linear(a, b) for a, b in zip(dims, dims[1:]))
        self.norms = nn.ModuleList(nn.LayerNorm(h) for h in hidden) if layer_norm else nn.ModuleList()

    def forward(self, x):
        last = len(self.layers) - 1
        for i, layer in enumerate(self.layers):
            x = layer(x)
            if i < last:
                if len(self.norms) > i:
                    x = self.norms[i](x)
                x = F.relu(x)
        return x


class Specialist:
    def __init__(self, cfg, batch):
        self.cfg = cfg
        ds = cfg["latent_dim"] + cfg["proprio_dim"]
        dc = cfg["chunk_len"] * cfg["action_dim"]
        self.ds, self.dc = ds, dc
        self.actor = Mlp(ds + dc, cfg["actor_hidden"], dc, False)
        self.q1 = Mlp(ds + dc, cfg["critic_hidden"], 1, True)
        self.q2 = Mlp(ds + dc, cfg["critic_hidden"], 1, True)
        self.t1 = Mlp(ds + dc, cfg["critic_hidden"], 1, True)
        self.t2 = Mlp(ds + dc, cfg["critic_hidden"], 1, True)
        self.t1.load_state_dict(self.q1.state_dict())
        self.t2.load_state_dict(self.q2.state_dict())
        for p in list(self.t1.parameters()) + list(self.t2.parameters()):
            p.requires_grad_(False)
        self.critic_params = list(self.q1.parameters()) + list(self.q2.parameters())
        self.target_params = list(self.t1.parameters()) + list(self.t2.parameters())
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=cfg["actor_lr"], eps=1e-8)
        self.critic_opt = torch.optim.Adam(self.critic_params, lr=cfg["critic_lr"], eps=1e-8)
        self.updates = 0
        # The Rust side's batch (the same numbers), as tensors once: a sampled batch is host data on both sides.
        t = lambda k, cols: torch.tensor(batch[k], dtype=torch.float32).reshape(-1, cols)  # noqa: E731
        self.b = {
            "state": t("state", ds),
            "reference": t("reference", dc),
            "action": t("action", dc),
            "reward_sum": t("reward_sum", 1),
            "bootstrap": t("bootstrap", 1),
            "next_state": t("next_state", ds),
            "next_reference": t("next_reference", dc),
        }

    def mean(self, s, ref):
        return torch.tanh(self.actor(torch.cat([s, ref], 1)))

    def update(self):
        cfg, b = self.cfg, self.b
        n = b["state"].shape[0]
        stats = {}
        with torch.no_grad():
            noise = (torch.randn(n, self.dc) * cfg["action_std"]).clamp(-cfg["target_noise_clip"],
                                                                        cfg["target_noise_clip"])
            a_next = (self.mean(b["next_state"], b["next_reference"]) + noise).clamp(-1.0, 1.0)
            x_next = torch.cat([b["next_state"], a_next], 1)
            q_next = torch.minimum(self.t1(x_next), self.t2(x_next))
            y = b["reward_sum"] + b["bootstrap"] * q_next
        x = torch.cat([b["state"], b["action"]], 1)
        q1, q2 = self.q1(x), self.q2(x)
        stats["q_mean"] = q1.detach().mean().item()
        loss = (q1 - y).square().mean() + (q2 - y).square().mean()
        stats["critic_loss"] = loss.item()
        self.critic_opt.zero_grad(set_to_none=True)
        loss.backward()
        self.critic_opt.step()
        self.updates += 1
        if self.updates % cfg["critic_updates_per_actor"] == 0:
            self.actor_step(stats)
        with torch.no_grad():
            torch._foreach_lerp_(self.target_params, self.critic_params, cfg["tau"])
        return stats

    def actor_step(self, stats):
        cfg, b = self.cfg, self.b
        n = b["state"].shape[0]
        c, da = cfg["chunk_len"], cfg["action_dim"]
        lq, lr = 0.05, 7.0  # λ_Q, λ_ref at the start of the Progress schedules
        keep = (torch.rand(n, 1) >= cfg["ref_dropout"]).float()
        ref_true = b["reference"]
        a_hat = self.mean(b["state"], ref_true * keep)
        q = self.q1(torch.cat([b["state"], a_hat], 1)).mean()
        stats["actor_q"] = q.detach().item()
        loss = q * -lq
        dev = (a_hat - ref_true).square().mean()
        stats["actor_deviation"] = dev.detach().item()
        loss = loss + dev * lr
        if c > 1:
            rows = a_hat.reshape(n, c, da)
            smooth = (rows[:, 1:] - rows[:, :-1]).square().mean()
            stats["actor_smoothness"] = smooth.detach().item()
            if cfg["lambda_delta"] != 0.0:
                loss = loss + smooth * cfg["lambda_delta"]
        stats["actor_loss"] = loss.item()
        self.actor_opt.zero_grad(set_to_none=True)
        loss.backward()
        self.actor_opt.step()


# ---------------------------------------------------------------------------------------------- generalist


class Mha(nn.Module):
    def __init__(self, d, heads):
        super().__init__()
        self.h, self.dk = heads, d // heads
        self.q, self.k, self.v, self.o = (nn.Linear(d, d) for _ in range(4))

    def split(self, x, lin):
        b, l, _ = x.shape
        return lin(x).reshape(b, l, self.h, self.dk).transpose(1, 2)

    def forward(self, q, kv, mask=None):
        b, l, d = q.shape
        scores = self.split(q, self.q) @ self.split(kv, self.k).transpose(2, 3) / self.dk**0.5
        if mask is not None:
            scores = scores.masked_fill(mask, torch.finfo(torch.float32).min)
        w = torch.softmax(scores, 3)
        ctx = (w @ self.split(kv, self.v)).transpose(1, 2).reshape(b, l, d)
        return self.o(ctx)


class Ffn(nn.Module):
    def __init__(self, d, dff):
        super().__init__()
        self.inner, self.outer = nn.Linear(d, dff), nn.Linear(dff, d)

    def forward(self, x):
        return self.outer(F.gelu(self.inner(x)))


class EncoderLayer(nn.Module):
    def __init__(self, d, dff, heads):
        super().__init__()
        self.mha, self.ffn = Mha(d, heads), Ffn(d, dff)
        self.n1, self.n2 = nn.LayerNorm(d), nn.LayerNorm(d)

    def forward(self, x, mask):
        h = self.n2(x)
        x = x + self.mha(h, h, mask)
        return x + self.ffn(self.n1(x))


class DecoderLayer(nn.Module):
    def __init__(self, d, dff, heads):
        super().__init__()
        self.self_attn, self.cross, self.ffn = Mha(d, heads), Mha(d, heads), Ffn(d, dff)
        self.n1, self.n2, self.n3 = nn.LayerNorm(d), nn.LayerNorm(d), nn.LayerNorm(d)

    def forward(self, x, memory):
        h = self.n3(x)
        x = x + self.self_attn(h, h)
        x = x + self.cross(self.n1(x), memory)
        return x + self.ffn(self.n2(x))


def film_act(h, film, act):
    gamma, beta = film.chunk(2, -1)
    x = h + h * gamma + beta
    return F.gelu(x) if act == "gelu" else F.relu(x)


class Vla(nn.Module):
    def __init__(self, cfg):
        super().__init__()
        d, self.cfg = cfg["d_model"], cfg
        n_cam = len(cfg["cameras"])
        g = cfg["image_size"] // cfg["patch"]
        p = cfg["patch"]
        kh, k = cfg["keypoint_hidden"], cfg["keypoints"]
        apq = cfg["actions_per_query"]
        self.n_cam, self.g, self.p, self.k = n_cam, g, p, k
        self.patch_embed = nn.Linear(p * p * 3, d)
        self.patch_film = nn.Linear(d, 2 * d)
        self.patch_out = nn.Linear(d, d)
        self.img_pos = nn.Parameter(torch.randn(n_cam * g * g, d) * 0.02)
        self.kp_in = nn.Linear(3, kh)
        self.kp_film = nn.Linear(d, 2 * kh)
        self.kp_logits = nn.Linear(kh, k)
        self.kp_embed = nn.Linear(2, d)
        self.kp_cam = nn.Parameter(torch.randn(n_cam * k, d) * 0.02)
        self.lang_embed = nn.Linear(cfg["vocab_size"], d, bias=False)
        self.lang_pos = nn.Parameter(torch.randn(cfg["max_lang_tokens"], d) * 0.02)
        self.state_embed = nn.Linear(cfg["proprio_dim"], d)
        self.prefix = nn.ModuleList(EncoderLayer(d, cfg["d_ff"], cfg["n_heads"]) for _ in range(cfg["prefix_layers"]))
        self.prefix_norm = nn.LayerNorm(d)
        self.queries = nn.Parameter(torch.randn(cfg["horizon"] // apq, d) * 0.02)
        self.action_in = nn.Linear(cfg["action_dim"] * apq, d)
        self.time_in = nn.Linear(d, d)
        self.expert = nn.ModuleList(DecoderLayer(d, cfg["d_ff"], cfg["n_heads"]) for _ in range(cfg["expert_layers"]))
        self.action_out = nn.Linear(d, cfg["action_dim"] * apq)
        # Pixel coordinates in the patch order (see `pixel_coords` in vla/model.rs).
        s = g * p
        xs, ys = [], []
        for py in range(g):
            for px in range(g):
                for y in range(p):
                    for x in range(p):
                        xs.append(((px * p + x) + 0.5) / s * 2 - 1)
                        ys.append(((py * p + y) + 0.5) / s * 2 - 1)
        self.register_buffer("cx", torch.tensor(xs).reshape(1, 1, -1, 1))
        self.register_buffer("cy", torch.tensor(ys).reshape(1, 1, -1, 1))
        l = cfg_prefix_len(cfg)
        mask = torch.zeros(l, l, dtype=torch.bool)
        if cfg.get("state_attention", "full") == "isolated":
            mask[:-1, -1] = True
        self.register_buffer("mask", mask.reshape(1, 1, l, l))

    def forward(self, patches, lang, state):
        cfg = self.cfg
        b = patches.shape[0]
        words = self.lang_embed(lang)
        lang_mean = words.mean(1, keepdim=True)
        h = film_act(self.patch_embed(patches), self.patch_film(lang_mean), "gelu")
        img = self.patch_out(h) + self.img_pos
        pix = patches.reshape(b, self.n_cam, -1, 3)
        film = self.kp_film(lang_mean).unsqueeze(1)
        hk = film_act(self.kp_in(pix), film, cfg["keypoint_activation"])
        w = torch.softmax(self.kp_logits(hk), 2)
        ex = (w * self.cx).sum(2, keepdim=True).transpose(2, 3)
        ey = (w * self.cy).sum(2, keepdim=True).transpose(2, 3)
        xy = torch.cat([ex, ey], 3).reshape(b, self.n_cam * self.k, 2)
        kp = self.kp_embed(xy) + self.kp_cam
        x = torch.cat([img, kp, words + self.lang_pos, self.state_embed(state).unsqueeze(1)], 1)
        for layer in self.prefix:
            x = layer(x, self.mask)
        prefix = self.prefix_norm(x)
        h, da, apq = cfg["horizon"], cfg["action_dim"], cfg["actions_per_query"]
        zeros = torch.zeros(b, h // apq, apq * da)
        q = self.queries + self.action_in(zeros) + self.time_in(torch.zeros(b, cfg["d_model"])).unsqueeze(1)
        for layer in self.expert:
            q = layer(q, prefix)
        return self.action_out(q).reshape(b, h, da)


def cfg_prefix_len(cfg):
    n_cam = len(cfg["cameras"])
    g = cfg["image_size"] // cfg["patch"]
    return n_cam * (g * g + cfg["keypoints"]) + cfg["max_lang_tokens"] + 1


class VlaStep:
    def __init__(self, cfg, batch_size, lr):
        self.cfg, self.batch_size, self.lr = cfg, batch_size, lr
        self.model = Vla(cfg)
        self.opt = torch.optim.Adam(self.model.parameters(), lr=lr, eps=1e-5)
        g = torch.Generator().manual_seed(7)
        s, n_cam = cfg["image_size"], len(cfg["cameras"])
        # Four episodes of 60 random frames, as the Rust side's bench data.
        self.episodes, self.ep_len = 4, 60
        n = self.episodes * self.ep_len
        self.frames = torch.randint(0, 256, (n, n_cam, s, s, 3), dtype=torch.uint8, generator=g)
        self.states = torch.rand(n, cfg["proprio_dim"], generator=g) * 2 - 1
        self.actions = torch.rand(n, cfg["action_dim"], generator=g) * 2 - 1
        self.tokens = torch.randint(0, cfg["vocab_size"], (self.episodes, cfg["max_lang_tokens"]), generator=g)
        nrm = cfg["normalization"]
        self.s_mean, self.s_std = torch.tensor(nrm["state_mean"]), torch.tensor(nrm["state_std"])
        self.a_mean, self.a_std = torch.tensor(nrm["action_mean"]), torch.tensor(nrm["action_std"])
        h = cfg["horizon"]
        self.hw = 1.0 / (1.0 + torch.arange(h, dtype=torch.float32) / 10.0)

    def batch(self):
        cfg = self.cfg
        b, h, p = self.batch_size, cfg["horizon"], cfg["patch"]
        s, g, n_cam = cfg["image_size"], cfg["image_size"] // cfg["patch"], len(cfg["cameras"])
        idx = torch.randint(0, self.episodes * self.ep_len, (b,))
        ep, t = idx // self.ep_len, idx % self.ep_len
        f = self.frames[idx].float() / 255.0
        f = (f - 0.5) * 4.0  # [B, cam, S, S, 3]
        patches = f.reshape(b, n_cam, g, p, g, p, 3).permute(0, 1, 2, 4, 3, 5, 6).reshape(b, n_cam * g * g, p * p * 3)
        lang = F.one_hot(self.tokens[ep], cfg["vocab_size"]).float()
        state = (self.states[idx] - self.s_mean) / self.s_std
        k = torch.arange(h)
        j = (t.unsqueeze(1) + k).clamp(max=self.ep_len - 1)
        inside = (t.unsqueeze(1) + k) < self.ep_len
        acts = (self.actions[(ep * self.ep_len).unsqueeze(1) + j] - self.a_mean) / self.a_std
        mask = torch.where(inside, self.hw, torch.zeros(())).unsqueeze(2)
        return patches, lang, state, acts, mask

    def step(self):
        patches, lang, state, target, mask = self.batch()
        denom = max(mask.sum().item() * self.cfg["action_dim"], 1.0)
        pred = self.model(patches, lang, state)
        loss = ((pred - target).square() * mask).sum() / denom
        value = loss.item()
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        for prm in self.model.parameters():
            torch.nn.utils.clip_grad_norm_(prm, 1.0, foreach=False)
        self.opt.step()
        return value


def main():
    with open(sys.argv[1]) as f:
        cfg = json.load(f)
    torch.manual_seed(0)
    work = {
        "specialist": Specialist(cfg["specialist"], cfg["specialist_batch"]).update,
        "vla": VlaStep(cfg["vla"], cfg["vla_batch_size"], cfg["vla_lr"]).step,
    }
    print(json.dumps({"ready": True, "torch": torch.__version__, "threads": torch.get_num_threads(),
                      "capability": torch.backends.cpu.get_cpu_capability()}), flush=True)
    for line in sys.stdin:
        name, n = line.split()
        fn, n = work[name], int(n)
        start = time.perf_counter()
        for _ in range(n):
            fn()
        secs = time.perf_counter() - start
        print(json.dumps({"workload": name, "steps": n, "secs": secs}), flush=True)


if __name__ == "__main__":
    main()
