#!/usr/bin/env python3
"""Plain-numpy reference of the UniMem additions (keyframe video encoder, event head, joint
loss), built on tools/pi05_reference.py. Written from the issue / reference spec §3, not from the
Rust code: explicit per-patch loops over frames for the temporal blocks, float64.

    python tools/unimem_reference.py --config configs/pi05_tiny.json \
        --ckpt tests/fixtures/pi05_tiny/ckpt_f32.safetensors \
        --dir tests/fixtures/unimem_tiny

Reads DIR/{video.json, head.safetensors, inputs.safetensors}; writes DIR/reference.safetensors.
Pinned packages: numpy==2.2.6 safetensors==0.8.0.

Temporal block (layer l in temporal_layers), frames i = 0 (oldest) .. T-1 (current):
  pe = "residual_absolute": x_i += pe(T-1-i) in the residual, then K/V/Q from LN1(x).
  pe = "relative_kv": query i sees key j <= i with LN1(x_j) + pe(i-j) as K/V input.
  attn = "plain": x_i += out(sum_j p_ij V_ij); attn = "delta": x_i += W_out sum_j p_ij (V_ij - V_ii).
  then the layer's spatial attention and MLP. pe(p)[d] = sin(p / base^(d/D)).
"""
import argparse
import json
import os
import sys

import numpy as np
from safetensors.numpy import load_file, save_file

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import pi05_reference as ref  # noqa: E402

VIS, PROJ, LLM = ref.VIS, ref.PROJ, ref.LLM


def sine(pos, d, base):
    return np.sin(pos / base ** (np.arange(d) / d))


def lin(p, key, x, bias=True):
    return ref.dense(p, key, x, bias)


def video_tower(p, c, v, frames):
    """frames [N, T, 3, S, S] -> post-LN tower output of the last frame [N, tokens, width]."""
    n, t = frames.shape[:2]
    ps, g = c["patch_size"], frames.shape[-1] // c["patch_size"]
    kern = p[VIS + ".embeddings.patch_embedding.weight"]
    flat = frames.reshape(n * t, *frames.shape[2:])
    toks = np.zeros((n * t, g * g, kern.shape[0]))
    for i in range(g):
        for j in range(g):
            toks[:, i * g + j] = np.einsum("nchw,ochw->no", flat[:, :, i * ps:(i + 1) * ps, j * ps:(j + 1) * ps], kern)
    x = toks + p[VIS + ".embeddings.patch_embedding.bias"] + p[VIS + ".embeddings.position_embedding.weight"][None]
    D = x.shape[-1]
    x = x.reshape(n, t, g * g, D)
    nh = c["heads"]
    dh = D // nh
    for l in range(c["depth"]):
        k = f"{VIS}.encoder.layers.{l}"
        if l in v["temporal_layers"]:
            if v["pe"] == "residual_absolute":
                for i in range(t):
                    x[:, i] = x[:, i] + sine(t - 1 - i, D, v["pe_base"])
            new = x.copy()
            for i in range(t):  # query frame
                hq = ref.layer_norm(p, k + ".layer_norm1", x[:, i], c["eps"])
                q = lin(p, k + ".self_attn.q_proj", hq).reshape(n, -1, nh, dh)
                ks, vs = [], []
                for j in range(i + 1):
                    h = ref.layer_norm(p, k + ".layer_norm1", x[:, j], c["eps"])
                    if v["pe"] == "relative_kv":
                        h = h + sine(i - j, D, v["pe_base"])
                    ks.append(lin(p, k + ".self_attn.k_proj", h).reshape(n, -1, nh, dh))
                    vs.append(lin(p, k + ".self_attn.v_proj", h).reshape(n, -1, nh, dh))
                K, V = np.stack(ks, 3), np.stack(vs, 3)  # [n, S, H, j, dh]
                logits = np.einsum("nshd,nshjd->nshj", q, K) * dh ** -0.5
                pr = ref.softmax(logits, -1)
                if v["attn"] == "delta":
                    V = V - V[:, :, :, i:i + 1]
                a = np.einsum("nshj,nshjd->nshd", pr, V).reshape(n, -1, D)
                if v["attn"] == "plain":
                    new[:, i] = x[:, i] + lin(p, k + ".self_attn.out_proj", a)
                else:
                    new[:, i] = x[:, i] + np.einsum("...i,oi->...o", a, p[k + ".self_attn.out_proj.weight"])
            x = new
        # spatial attention + MLP per frame (same as pi05_reference.siglip's layer body)
        y = x.reshape(n * t, g * g, D)
        h = ref.layer_norm(p, k + ".layer_norm1", y, c["eps"])
        q = lin(p, k + ".self_attn.q_proj", h).reshape(n * t, g * g, nh, -1)
        kk = lin(p, k + ".self_attn.k_proj", h).reshape(n * t, g * g, nh, -1)
        vv = lin(p, k + ".self_attn.v_proj", h).reshape(n * t, g * g, nh, -1)
        lg = np.einsum("nqhd,nkhd->nhqk", q, kk) * q.shape[-1] ** -0.5
        a = np.einsum("nhqk,nkhd->nqhd", ref.softmax(lg, -1), vv).reshape(n * t, g * g, -1)
        y = y + lin(p, k + ".self_attn.out_proj", a)
        h = ref.layer_norm(p, k + ".layer_norm2", y, c["eps"])
        y = y + lin(p, k + ".mlp.fc2", ref.gelu_tanh(lin(p, k + ".mlp.fc1", h)))
        x = y.reshape(n, t, g * g, D)
    return ref.layer_norm(p, VIS + ".post_layernorm", x[:, -1], c["eps"])


def event_head(h, z, eps):
    y = lin(h, "phase_head.fc1", z)
    mu = y.mean(-1, keepdims=True)
    var = ((y - mu) ** 2).mean(-1, keepdims=True)
    y = (y - mu) / np.sqrt(var + eps) * h["phase_head.norm.weight"] + h["phase_head.norm.bias"]
    y = ref.gelu_tanh(ref.gelu_tanh(y) @ h["phase_head.fc2.weight"].T + h["phase_head.fc2.bias"])
    return lin(h, "phase_head.out", y)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--config", required=True)
    ap.add_argument("--ckpt", required=True)
    ap.add_argument("--dir", required=True)
    a = ap.parse_args()
    cfg = json.load(open(a.config))
    vcfg = json.load(open(os.path.join(a.dir, "video.json")))
    p = {k: x.astype(np.float64) for k, x in load_file(a.ckpt).items()}
    head = {k: x.astype(np.float64) for k, x in load_file(os.path.join(a.dir, "head.safetensors")).items()}
    inp = load_file(os.path.join(a.dir, "inputs.safetensors"))
    frames = inp["frames"].astype(np.float64)  # [B, cams, T, 3, S, S]
    b, ncam, t = frames.shape[:3]
    out = {}
    prefix = valid_prefix = None
    for mode, v in (("unimem", vcfg["unimem"]), ("reference", vcfg["reference"])):
        tower = video_tower(p, cfg["siglip"], v, frames.reshape(b * ncam, t, *frames.shape[3:]))
        vis = lin(p, PROJ, tower).reshape(b, -1, cfg["siglip"]["proj_dim"])
        out[f"vision_{mode}"] = vis
        if mode == "unimem":
            ids = inp["tokens"].astype(np.int64)
            text = p[LLM + ".embed_tokens.weight"][ids] * np.sqrt(cfg["gemma"]["width"])
            prefix = np.concatenate([vis, text], axis=1)
            T = vis.shape[1] // ncam
            valid_prefix = np.concatenate([np.repeat(inp["image_masks"].astype(bool), T, axis=1), inp["token_masks"].astype(bool)], axis=1)
    noise, actions, tt = (inp[k].astype(np.float64) for k in ("noise", "actions", "t"))
    x_t = tt[:, None, None] * noise + (1 - tt[:, None, None]) * actions
    _, prefix_out, v_t = ref.joint(p, cfg, prefix, x_t, tt, valid_prefix)
    flow = np.mean((v_t - (noise - actions)) ** 2)
    last = np.array([np.nonzero(r)[0].max() for r in valid_prefix])
    z = prefix_out[np.arange(b), last]
    logits = event_head(head, z, vcfg["head"]["ln_eps"])
    ne = vcfg["head"]["num_events"]
    labels = inp["labels"].astype(np.int64)
    cls = np.where(labels < 0, ne, labels)
    lse = np.log(np.exp(logits - logits.max(-1, keepdims=True)).sum(-1)) + logits.max(-1)
    ce = lse - logits[np.arange(b), cls]
    w = np.where(labels < 0, vcfg["loss"]["null_weight"], vcfg["loss"]["event_weight"])
    event = vcfg["loss"]["lambda"] * np.mean(w * ce)
    out.update({"v_t": v_t, "logits": logits, "probs": ref.softmax(logits, -1), "flow_loss": np.array([flow]),
                "event_loss": np.array([event]), "total_loss": np.array([flow + event])})
    dst = os.path.join(a.dir, "reference.safetensors")
    save_file({k: np.ascontiguousarray(x, dtype=np.float32) for k, x in out.items()}, dst)
    print(f"wrote {dst}: flow={flow:.6f} event={event:.6f}")


if __name__ == "__main__":
    main()
