#!/usr/bin/env python3
"""By-hand parity of the Burn pi0.5 against lerobot's PyTorch `PI05Pytorch` (lerobot 0.6.1).

Builds lerobot's model at our config (tiny, mid, ...), loads the same openpi-layout safetensors
checkpoint and inputs as tools/pi05_reference.py, and writes the same output names, all taken
from lerobot's own entry points: `PI05Pytorch.forward` (loss; v_t from a hook on
action_out_proj) and `PI05Pytorch.sample_actions` (KV-cached prefix + Euler steps; the prefix
hidden states from hooks on the Gemma layers and final norm of its prefix pass). Float32.

    python tools/pi05_torch_parity.py --config configs/pi05_tiny.json \
        --ckpt tests/fixtures/pi05_tiny/ckpt_f32.safetensors \
        --inputs tests/fixtures/pi05_tiny/inputs.safetensors \
        --out tests/fixtures/pi05_tiny/reference_torch.safetensors

Needs Python >= 3.12 (lerobot 0.6 uses PEP 695 syntax) and the pins of
tools/parity-requirements.txt. `--bench N [--threads T]` instead times `sample_actions` N times
at batch 1 (benchmarks/pi05_cpu_vs_torch.sh).

lerobot hard-codes some pi0.5 sizes; we override them for small configs:
  * `compute_layer_complete` reshapes attention to 8 query heads, so gemma.heads ==
    expert.heads == 8 (tiny and mid satisfy this; checked below);
  * `get_gemma_config` only knows gemma_2b / gemma_300m: replaced by our widths;
  * `PaliGemmaWithExpertModel.__init__` sets the SigLIP MLP (4304), projector dim (2048) and
    vocab (257152) after building the HF config: those fields are pinned to our config.
"""
import argparse
import json
import time

import numpy as np
import torch
from safetensors.numpy import load_file as load_np
from safetensors.numpy import save_file
from safetensors.torch import load_file as load_torch


def patch_lerobot(cfg):
    import lerobot.policies.pi05.modeling_pi05 as mp

    g, e, s = cfg["gemma"], cfg["expert"], cfg["siglip"]
    if g["heads"] != 8 or e["heads"] != 8:
        raise SystemExit("lerobot's compute_layer_complete hard-codes 8 query heads")

    def gemma_config(variant):
        c = g if variant == "gemma_2b" else e
        return mp.GemmaConfig(width=c["width"], depth=c["depth"], mlp_dim=c["mlp_dim"],
                              num_heads=c["heads"], num_kv_heads=c["kv_heads"], head_dim=c["head_dim"])

    real = getattr(mp, "_unpatched_paligemma", mp.PaliGemmaForConditionalGenerationWithPiGemma)
    mp._unpatched_paligemma = real

    def paligemma(config):
        # Runs after lerobot has filled in its hard-coded pi0.5 sizes: put ours back.
        vc, tc = config.vision_config, config.text_config
        for k, v in {"intermediate_size": s["mlp_dim"], "projection_dim": s["proj_dim"], "hidden_size": s["width"],
                     "num_hidden_layers": s["depth"], "num_attention_heads": s["heads"],
                     "patch_size": s["patch_size"], "image_size": s["image_size"], "layer_norm_eps": s["eps"]}.items():
            setattr(vc, k, v)
        tc.vocab_size = g["vocab"]
        tc.rms_norm_eps = g["eps"]
        return real(config=config)

    mp.get_gemma_config = gemma_config
    mp.PaliGemmaForConditionalGenerationWithPiGemma = paligemma
    return mp


def build(cfg, ckpt):
    """lerobot's PI05Pytorch at `cfg`, with the checkpoint's weights if `ckpt` is given."""
    mp = patch_lerobot(cfg)
    from lerobot.policies.pi05.configuration_pi05 import PI05Config

    s, e = cfg["siglip"], cfg["expert"]
    pc = PI05Config(chunk_size=cfg["action_horizon"], n_action_steps=cfg["action_horizon"],
                    max_action_dim=e["action_dim"], max_state_dim=e["action_dim"], dtype="float32",
                    image_resolution=(s["image_size"], s["image_size"]),
                    tokenizer_max_length=cfg["max_token_len"], num_inference_steps=cfg["flow"]["num_steps"],
                    min_period=e["min_period"], max_period=e["max_period"], device="cpu")
    model = mp.PI05Pytorch(pc).eval()
    pw = model.paligemma_with_expert
    for sub in (pw.paligemma.model.language_model, pw.gemma_expert.model, pw.paligemma.model.vision_tower):
        sub.config._attn_implementation = "eager"
    for name, c in (("gemma", pw.paligemma.config.text_config), ("expert", pw.gemma_expert.config)):
        if c.rms_norm_eps != cfg[name]["eps"] or c.rope_parameters["rope_theta"] != cfg["gemma"]["rope_theta"]:
            raise SystemExit(f"{name}: lerobot's eps/rope_theta differ from the config")
    if ckpt:
        sd = load_torch(ckpt)
        missing, unexpected = model.load_state_dict(sd, strict=False)
        # Heads we never use (the LM head, tied to embed_tokens when absent) may be missing.
        missing = [k for k in missing if not k.endswith("lm_head.weight")]
        if missing or unexpected:
            raise SystemExit(f"checkpoint mismatch: missing {missing}, unexpected {unexpected}")
    return mp, model


def load_inputs(path, batch=None):
    inp = {k: torch.from_numpy(v) for k, v in load_np(path).items()}
    if batch is not None:
        inp = {k: v[:batch] for k, v in inp.items()}
    images = inp["images"].float()
    ncam = images.shape[1]
    imgs = [images[:, c] for c in range(ncam)]
    img_masks = [inp["image_masks"][:, c].bool() for c in range(ncam)]
    return imgs, img_masks, inp["tokens"].long(), inp["token_masks"].bool(), inp


def reference(cfg, model, inputs):
    imgs, img_masks, tokens, tmask, inp = load_inputs(inputs)
    noise, actions, t = inp["noise"].float(), inp["actions"].float(), inp["t"].float()
    pw = model.paligemma_with_expert
    lm = pw.paligemma.model.language_model
    out = {}
    with torch.no_grad():
        out["vision"] = torch.cat([pw.embed_image(im) for im in imgs], dim=1)

        v_t = []
        h = model.action_out_proj.register_forward_hook(lambda m, i, o: v_t.append(o))
        loss = model.forward(imgs, img_masks, tokens, tmask, actions, noise, t)
        h.remove()
        out["loss"] = loss.mean().reshape(1)
        out["v_t"] = v_t[0]

        hidden, final = [], []
        hooks = [layer.register_forward_hook(lambda m, i, o: hidden.append(o)) for layer in lm.layers]
        hooks.append(lm.norm.register_forward_hook(lambda m, i, o: final.append(o[0])))
        out["actions"] = model.sample_actions(imgs, img_masks, tokens, tmask, noise=noise.clone())
        for hk in hooks:
            hk.remove()
        if len(hidden) != cfg["gemma"]["depth"] or len(final) != 1:
            raise SystemExit(f"expected one prefix pass, got {len(hidden)} layer and {len(final)} norm calls")
        # Padding rows attend to nothing valid and hold arbitrary values: zero them (as the
        # numpy reference does).
        _, pad, _ = model.embed_prefix(imgs, img_masks, tokens, tmask)
        keep = pad[..., None].float()
        for l, x in enumerate(hidden):
            out[f"prefix_hidden_{l}"] = x * keep
        out["prefix_out"] = final[0] * keep
    return out


def random_inputs(cfg, seed=2):
    """Batch-1 inputs of the config's shapes (for timing: values do not change the work)."""
    g = torch.Generator().manual_seed(seed)
    s = cfg["siglip"]["image_size"]
    imgs = [torch.rand(1, 3, s, s, generator=g) * 2 - 1 for _ in range(cfg["num_cameras"])]
    img_masks = [torch.ones(1, dtype=torch.bool) for _ in imgs]
    tokens = torch.randint(0, cfg["gemma"]["vocab"], (1, cfg["max_token_len"]), generator=g)
    tmask = torch.ones(1, cfg["max_token_len"], dtype=torch.bool)
    noise = torch.randn(1, cfg["action_horizon"], cfg["expert"]["action_dim"], generator=g)
    return imgs, img_masks, tokens, tmask, noise


def bench(cfg, model, inputs, iters):
    if inputs:
        imgs, img_masks, tokens, tmask, inp = load_inputs(inputs, batch=1)
        noise = inp["noise"].float()
    else:
        imgs, img_masks, tokens, tmask, noise = random_inputs(cfg)
    ms = []
    with torch.no_grad():
        model.sample_actions(imgs, img_masks, tokens, tmask, noise=noise.clone())  # warm-up
        for _ in range(iters):
            t0 = time.perf_counter()
            model.sample_actions(imgs, img_masks, tokens, tmask, noise=noise.clone())
            ms.append((time.perf_counter() - t0) * 1e3)
    ms.sort()
    return ms


def bench_prefix(cfg, model, iters):
    """The prefix fill alone, as sample_actions runs it: embed_prefix (vision + tokens) and the
    Gemma pass that fills the KV cache, each timed (ms lists, sorted)."""
    import lerobot.policies.pi05.modeling_pi05 as mp

    imgs, img_masks, tokens, tmask, _ = random_inputs(cfg)
    lm = model.paligemma_with_expert.paligemma.model.language_model
    embed_ms, fill_ms = [], []
    with torch.no_grad():
        for i in range(iters + 1):  # the first pass is a warm-up
            t0 = time.perf_counter()
            embs, pad, att = model.embed_prefix(imgs, img_masks, tokens, tmask)
            t1 = time.perf_counter()
            att4 = mp.prepare_attention_masks_4d(mp.make_att_2d_masks(pad, att))
            lm.config._attn_implementation = "eager"  # noqa: SLF001 (what sample_actions sets)
            model.paligemma_with_expert.forward(attention_mask=att4, position_ids=torch.cumsum(pad, dim=1) - 1,
                                                past_key_values=None, inputs_embeds=[embs, None], use_cache=True)
            t2 = time.perf_counter()
            if i:
                embed_ms.append((t1 - t0) * 1e3)
                fill_ms.append((t2 - t1) * 1e3)
    return sorted(embed_ms), sorted(fill_ms)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--config", required=True)
    ap.add_argument("--ckpt", help="openpi-layout safetensors (random lerobot init if absent, --bench only)")
    ap.add_argument("--inputs", help="inputs safetensors (random batch-1 inputs if absent, --bench only)")
    ap.add_argument("--out")
    ap.add_argument("--bench", type=int, default=0, help="time sample_actions (batch 1) N times instead")
    ap.add_argument("--threads", type=int, default=0)
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    cfg = json.load(open(args.config))
    if not args.bench and not (args.ckpt and args.inputs and args.out):
        raise SystemExit("--ckpt, --inputs and --out are required unless --bench")
    _, model = build(cfg, args.ckpt)
    if args.bench:
        ms = bench(cfg, model, args.inputs, args.bench)
        print(f"torch: {torch.get_num_threads()} threads, sample_actions median {ms[len(ms) // 2]:.1f} ms "
              f"(min {ms[0]:.1f}, max {ms[-1]:.1f}, {len(ms)} runs)")
        emb, fill = bench_prefix(cfg, model, args.bench)
        print(f"torch: split: embed_prefix median {emb[len(emb) // 2]:.1f} ms, "
              f"fill_cache median {fill[len(fill) // 2]:.1f} ms ({len(fill)} runs)")
        return
    out = reference(cfg, model, args.inputs)
    save_file({k: np.ascontiguousarray(v.float().numpy()) for k, v in out.items()}, args.out)
    print(f"wrote {args.out}: loss={out['loss'].item():.6f} actions[0,0,:4]={out['actions'][0, 0, :4].numpy()}")


if __name__ == "__main__":
    main()
