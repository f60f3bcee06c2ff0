#!/usr/bin/env python3
"""Plain-numpy reference of pi0.5 (openpi/JAX formulation), for parity tests of the Burn model.

Written from openpi's model code as docs/model.md describes it, not from the Rust code: JAX-style einsums, explicit conv
loops, the split-half RoPE of openpi's gemma.py, big_vision's make_attn_mask, and a full
(uncached) [prefix | suffix] pass at every Euler step. Computes in float64.

    python tools/pi05_reference.py --config configs/pi05_tiny.json \
        --ckpt tests/fixtures/pi05_tiny/ckpt_f32.safetensors \
        --inputs tests/fixtures/pi05_tiny/inputs.safetensors \
        --out tests/fixtures/pi05_tiny/reference.safetensors

Pinned packages: numpy==2.2.6 safetensors==0.8.0 (no torch needed).

Outputs (all float32): vision [B, cams*T, W]; prefix_hidden_{l} [B, P, W] after layer l;
prefix_out [B, P, W] (after the final norm; padding rows zeroed in both); v_t [B, H, D] at (x_t, t); loss [1];
actions [B, H, D] after num_steps Euler steps from `noise`.
"""
import argparse
import json

import numpy as np
from safetensors.numpy import load_file, save_file

MASK = -2.3819763e38
VIS = "paligemma_with_expert.paligemma.model.vision_tower.vision_model"
PROJ = "paligemma_with_expert.paligemma.model.multi_modal_projector.linear"
LLM = "paligemma_with_expert.paligemma.model.language_model"
EXP = "paligemma_with_expert.gemma_expert.model"


def gelu_tanh(x):
    return 0.5 * x * (1.0 + np.tanh(np.sqrt(2.0 / np.pi) * (x + 0.044715 * x ** 3)))


def silu(x):
    return x / (1.0 + np.exp(-x))


def dense(p, key, x, bias=True):
    # torch layout [out, in]
    y = np.einsum("...i,oi->...o", x, p[key + ".weight"])
    if bias:
        y = y + p[key + ".bias"]
    return y


def layer_norm(p, key, x, eps):
    mu = x.mean(-1, keepdims=True)
    var = ((x - mu) ** 2).mean(-1, keepdims=True)
    return (x - mu) / np.sqrt(var + eps) * p[key + ".weight"] + p[key + ".bias"]


def rms(x, eps):
    return x / np.sqrt((x * x).mean(-1, keepdims=True) + eps)


def softmax(x, axis):
    m = x.max(axis, keepdims=True)
    e = np.exp(x - m)
    return e / e.sum(axis, keepdims=True)


def siglip(p, c, img):
    """img [N, 3, S, S] -> [N, T, proj]."""
    n, _, s, _ = img.shape
    ps = c["patch_size"]
    g = s // ps
    kern = p[VIS + ".embeddings.patch_embedding.weight"]  # [W, 3, ps, ps]
    toks = np.zeros((n, g * g, kern.shape[0]))
    for i in range(g):
        for j in range(g):
            patch = img[:, :, i * ps:(i + 1) * ps, j * ps:(j + 1) * ps]
            toks[:, i * g + j] = np.einsum("nchw,ochw->no", patch, kern)
    x = toks + p[VIS + ".embeddings.patch_embedding.bias"] + p[VIS + ".embeddings.position_embedding.weight"][None]
    nh = c["heads"]
    for l in range(c["depth"]):
        k = f"{VIS}.encoder.layers.{l}"
        h = layer_norm(p, k + ".layer_norm1", x, c["eps"])
        q = dense(p, k + ".self_attn.q_proj", h).reshape(n, g * g, nh, -1)
        kk = dense(p, k + ".self_attn.k_proj", h).reshape(n, g * g, nh, -1)
        v = dense(p, k + ".self_attn.v_proj", h).reshape(n, g * g, nh, -1)
        logits = np.einsum("nqhd,nkhd->nhqk", q, kk) * q.shape[-1] ** -0.5
        a = np.einsum("nhqk,nkhd->nqhd", softmax(logits, -1), v).reshape(n, g * g, -1)
        x = x + dense(p, k + ".self_attn.out_proj", a)
        h = layer_norm(p, k + ".layer_norm2", x, c["eps"])
        x = x + dense(p, k + ".mlp.fc2", gelu_tanh(dense(p, k + ".mlp.fc1", h)))
    x = layer_norm(p, VIS + ".post_layernorm", x, c["eps"])
    return dense(p, PROJ, x)


def rope(x, pos, theta):
    """openpi gemma.py `_apply_rope`: x [B, S, N, H], first half pairs with second half."""
    h = x.shape[-1]
    frac = 2.0 * np.arange(h // 2) / h
    timescale = theta ** frac
    rad = pos[..., None] / timescale[None, None, :]
    rad = rad[..., None, :]
    sin, cos = np.sin(rad), np.cos(rad)
    a, b = np.split(x, 2, axis=-1)
    return np.concatenate([a * cos - b * sin, b * cos + a * sin], axis=-1)


def make_attn_mask(valid, ar):
    cum = np.cumsum(ar, axis=1)
    att = cum[:, None, :] <= cum[:, :, None]
    return att & (valid[:, None, :] & valid[:, :, None])


def posemb(t, dim, mn, mx):
    frac = np.linspace(0.0, 1.0, dim // 2)
    period = mn * (mx / mn) ** frac
    arg = t[:, None].astype(np.float64) * (2 * np.pi / period[None, :])
    return np.concatenate([np.sin(arg), np.cos(arg)], axis=-1)


def ada(p, key, x, cond, eps):
    m = dense(p, key, cond)[:, None, :]
    scale, shift, gate = np.split(m, 3, axis=-1)
    return rms(x, eps) * (1 + scale) + shift, gate


def joint(p, cfg, prefix, x_t, t, valid_prefix):
    """Uncached pass; returns (prefix hidden per layer, prefix_out, v_t)."""
    g, e = cfg["gemma"], cfg["expert"]
    b, P, _ = prefix.shape
    H = x_t.shape[1]
    valid = np.concatenate([valid_prefix, np.ones((b, H), bool)], axis=1)
    ar = np.concatenate([np.zeros((b, P), np.int64), np.ones((b, 1), np.int64), np.zeros((b, H - 1), np.int64)], axis=1)
    mask = make_attn_mask(valid, ar)  # [B, Q, K]
    pos = (np.cumsum(valid, axis=1) - 1).astype(np.float64)
    xs = dense(p, "action_in_proj", x_t)
    cond = silu(dense(p, "time_mlp_out", silu(dense(p, "time_mlp_in", posemb(t, e["width"], e["min_period"], e["max_period"])))))
    xp = prefix
    nq, nkv, hd = g["heads"], g["kv_heads"], g["head_dim"]
    grp = nq // nkv
    hidden = []
    for l in range(g["depth"]):
        kp, ke = f"{LLM}.layers.{l}", f"{EXP}.layers.{l}"
        hp = rms(xp, g["eps"]) * (1 + p[kp + ".input_layernorm.weight"])
        hs, gate1 = ada(p, ke + ".input_layernorm.dense", xs, cond, e["eps"])
        qs, ks, vs = [], [], []
        for key, h in ((kp, hp), (ke, hs)):
            qs.append(dense(p, key + ".self_attn.q_proj", h, False).reshape(b, -1, nq, hd))
            ks.append(dense(p, key + ".self_attn.k_proj", h, False).reshape(b, -1, nkv, hd))
            vs.append(dense(p, key + ".self_attn.v_proj", h, False).reshape(b, -1, nkv, hd))
        q = rope(np.concatenate(qs, 1), pos, g["rope_theta"]) * hd ** -0.5
        k = rope(np.concatenate(ks, 1), pos, g["rope_theta"])
        v = np.concatenate(vs, 1)
        T = q.shape[1]
        q = q.reshape(b, T, nkv, grp, hd)
        logits = np.einsum("btkgh,bskh->bkgts", q, k)
        logits = np.where(mask[:, None, None, :, :], logits, MASK)
        probs = softmax(logits, -1)
        a = np.einsum("bkgts,bskh->btkgh", probs, v).reshape(b, T, nq * hd)
        ap, as_ = a[:, :P], a[:, P:]
        xp = xp + dense(p, kp + ".self_attn.o_proj", ap, False)
        h = rms(xp, g["eps"]) * (1 + p[kp + ".post_attention_layernorm.weight"])
        xp = xp + dense(p, kp + ".mlp.down_proj", gelu_tanh(dense(p, kp + ".mlp.gate_proj", h, False)) * dense(p, kp + ".mlp.up_proj", h, False), False)
        hidden.append(xp)
        xs = xs + dense(p, ke + ".self_attn.o_proj", as_, False) * gate1
        h, gate2 = ada(p, ke + ".post_attention_layernorm.dense", xs, cond, e["eps"])
        xs = xs + dense(p, ke + ".mlp.down_proj", gelu_tanh(dense(p, ke + ".mlp.gate_proj", h, False)) * dense(p, ke + ".mlp.up_proj", h, False), False) * gate2
    prefix_out = rms(xp, g["eps"]) * (1 + p[LLM + ".norm.weight"])
    xs, _ = ada(p, EXP + ".norm.dense", xs, cond, e["eps"])
    v_t = dense(p, "action_out_proj", xs[:, -H:])
    return hidden, prefix_out, v_t


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--config", required=True)
    ap.add_argument("--ckpt", required=True)
    ap.add_argument("--inputs", required=True)
    ap.add_argument("--out", required=True)
    args = ap.parse_args()
    cfg = json.load(open(args.config))
    p = {k: v.astype(np.float64) for k, v in load_file(args.ckpt).items()}
    inp = load_file(args.inputs)
    images = inp["images"].astype(np.float64)  # [B, C, 3, S, S]
    b, ncam = images.shape[:2]
    s = cfg["siglip"]
    vis = siglip(p, s, images.reshape(b * ncam, *images.shape[2:]))
    T = vis.shape[1]
    vis = vis.reshape(b, ncam * T, -1)
    ids = inp["tokens"].astype(np.int64)
    text = p[LLM + ".embed_tokens.weight"][ids] * np.sqrt(cfg["gemma"]["width"])
    prefix = np.concatenate([vis, text], axis=1)
    img_valid = np.repeat(inp["image_masks"].astype(bool), T, axis=1)
    valid_prefix = np.concatenate([img_valid, inp["token_masks"].astype(bool)], axis=1)

    noise = inp["noise"].astype(np.float64)
    actions = inp["actions"].astype(np.float64)
    t = inp["t"].astype(np.float64)
    x_t = t[:, None, None] * noise + (1 - t[:, None, None]) * actions
    hidden, prefix_out, v_t = joint(p, cfg, prefix, x_t, t, valid_prefix)
    loss = np.mean((v_t - (noise - actions)) ** 2)

    steps = cfg["flow"]["num_steps"]
    dt = np.float32(-1.0 / steps)
    tt = np.float32(1.0)
    x = noise.copy()
    while tt >= -dt / 2:
        _, _, v = joint(p, cfg, prefix, x, np.full(b, tt, np.float64), valid_prefix)
        x = x + float(dt) * v
        tt = np.float32(tt + dt)

    # Padding rows attend to nothing valid and hold arbitrary values: zero them.
    keep = valid_prefix[..., None].astype(np.float64)
    out = {"vision": vis, "prefix_out": prefix_out * keep, "v_t": v_t, "loss": np.array([loss]), "actions": x}
    for l, h in enumerate(hidden):
        out[f"prefix_hidden_{l}"] = h * keep
    save_file({k: np.ascontiguousarray(v, dtype=np.float32) for k, v in out.items()}, args.out)
    print(f"wrote {args.out}: loss={loss:.6f} actions[0,0,:4]={x[0, 0, :4]}")


if __name__ == "__main__":
    main()
