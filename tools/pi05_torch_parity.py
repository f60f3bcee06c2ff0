#!/usr/bin/env python3
"""By-hand parity of the Burn pi0.5 against lerobot's PyTorch `PI05Pytorch` (NOT RUN YET).

torch and lerobot could not be installed on the machine this was written on, so this script
has never been executed and may need small fixes to the lerobot API. It loads the same
openpi-layout safetensors checkpoint and inputs as tools/pi05_reference.py and writes the
same output names, so `PI05_PARITY_DIR=... cargo test --test model_parity -- --ignored
compare_parity_dir` can compare against it after copying the output to reference.safetensors.

Pins (intended): pip install torch==2.9.0 'lerobot[pi]==0.6.2' safetensors==0.8.0 numpy==2.2.6
(lerobot 0.6.2 wants transformers>=5.4,<5.6).

Constraints of lerobot's code that the config must satisfy:
  * `compute_layer_complete` hard-codes 8 query heads, so gemma.heads == expert.heads == 8
    (Pi05Config::tiny() and ::mid() satisfy this);
  * `PaliGemmaWithExpertModel.__init__` hard-codes the SigLIP MLP (4304) and the projector dim
    (2048); the monkeypatch below pins them to the config's values instead.

    python tools/pi05_torch_parity.py --config configs/pi05_tiny.json \
        --ckpt tests/fixtures/pi05_tiny/ckpt_f32.safetensors \
        --inputs tests/fixtures/pi05_tiny/inputs.safetensors --out /tmp/torch_ref.safetensors
"""
import argparse
import json

import numpy as np
import torch
from safetensors.numpy import load_file as load_np
from safetensors.numpy import save_file
from safetensors.torch import load_file as load_torch


def patch_lerobot(cfg):
    import lerobot.policies.pi05.modeling_pi05 as mp
    from transformers.models.auto import CONFIG_MAPPING

    g, e, s = cfg["gemma"], cfg["expert"], cfg["siglip"]

    def gemma_config(variant):
        c = g if variant == "gemma_2b" else e
        return mp.GemmaConfig(width=c["width"], depth=c["depth"], mlp_dim=c["mlp_dim"],
                              num_heads=c["heads"], num_kv_heads=c["kv_heads"], head_dim=c["head_dim"])

    mp.get_gemma_config = gemma_config
    pinned = {"intermediate_size": s["mlp_dim"], "projection_dim": s["proj_dim"], "hidden_size": s["width"],
              "num_hidden_layers": s["depth"], "num_attention_heads": s["heads"], "patch_size": s["patch_size"],
              "image_size": s["image_size"], "layer_norm_eps": s["eps"]}

    real = CONFIG_MAPPING["paligemma"]

    def paligemma_config():
        c = real()
        vc = c.vision_config
        for k, v in pinned.items():
            setattr(vc, k, v)
        cls = type(vc)

        class Pinned(cls):  # later assignments in lerobot's __init__ cannot undo the pins
            def __setattr__(self, k, v):
                super().__setattr__(k, pinned.get(k, v))

        vc.__class__ = Pinned
        c.text_config.vocab_size = g["vocab"]
        return c

    class Mapping(dict):
        def __getitem__(self, k):
            return paligemma_config if k == "paligemma" else CONFIG_MAPPING[k]

    mp.CONFIG_MAPPING = Mapping()
    return mp


def main():
    ap = argparse.ArgumentParser()
    for a in ("--config", "--ckpt", "--inputs", "--out"):
        ap.add_argument(a, required=True)
    args = ap.parse_args()
    cfg = json.load(open(args.config))
    mp = patch_lerobot(cfg)
    from lerobot.policies.pi05.configuration_pi05 import PI05Config

    s, e = cfg["siglip"], cfg["expert"]
    pc = PI05Config(chunk_size=cfg["action_horizon"], n_action_steps=cfg["action_horizon"],
                    max_action_dim=e["action_dim"], max_state_dim=e["action_dim"], dtype="float32",
                    image_resolution=(s["image_size"], s["image_size"]),
                    tokenizer_max_length=cfg["max_token_len"], num_inference_steps=cfg["flow"]["num_steps"],
                    device="cpu")
    model = mp.PI05Pytorch(pc).eval()
    sd = load_torch(args.ckpt)
    missing, unexpected = model.load_state_dict(sd, strict=False)
    # embed_tokens may be tied to lm_head; the expert lm_head is unused.
    print("missing:", missing, "\nunexpected:", unexpected)

    inp = {k: torch.from_numpy(v) for k, v in load_np(args.inputs).items()}
    images = inp["images"].float()
    b, ncam = images.shape[:2]
    imgs = [images[:, c] for c in range(ncam)]
    img_masks = [inp["image_masks"][:, c].bool() for c in range(ncam)]
    tokens = inp["tokens"].long()
    tmask = inp["token_masks"].bool()
    noise, actions, t = inp["noise"].float(), inp["actions"].float(), inp["t"].float()

    out = {}
    with torch.no_grad():
        # vision embeddings
        out["vision"] = torch.cat([model.paligemma_with_expert.embed_image(im) for im in imgs], dim=1)
        # prefix hidden states after each layer (forward hooks), prefix-only pass
        prefix, pad, att = model.embed_prefix(imgs, img_masks, tokens, tmask)
        att2d = mp.make_att_2d_masks(pad, att)
        pos = torch.cumsum(pad, dim=1) - 1
        hidden = []
        lm = model.paligemma_with_expert.paligemma.model.language_model
        hooks = [layer.register_forward_hook(lambda m, i, o: hidden.append(o[0] if isinstance(o, tuple) else o))
                 for layer in lm.layers]
        (pout, _), _ = model.paligemma_with_expert.forward(
            attention_mask=mp.prepare_attention_masks_4d(att2d), position_ids=pos, past_key_values=None,
            inputs_embeds=[prefix, None], use_cache=False)
        for h in hooks:
            h.remove()
        keep = pad[..., None].float()
        for l, h in enumerate(hidden):
            out[f"prefix_hidden_{l}"] = h * keep
        out["prefix_out"] = pout * keep
        # v_t and loss at (x_t, t)
        losses = model.forward(imgs, img_masks, tokens, tmask, actions, noise, t)
        out["loss"] = losses.mean().reshape(1)
        x_t = t[:, None, None] * noise + (1 - t[:, None, None]) * actions
        suf, spad, satt, cond = model.embed_suffix(x_t, t)
        pad_all = torch.cat([pad, spad], 1)
        att_all = torch.cat([att, satt], 1)
        m4 = mp.prepare_attention_masks_4d(mp.make_att_2d_masks(pad_all, att_all))
        (_, sout), _ = model.paligemma_with_expert.forward(
            attention_mask=m4, position_ids=torch.cumsum(pad_all, 1) - 1, past_key_values=None,
            inputs_embeds=[prefix, suf], use_cache=False, adarms_cond=[None, cond])
        out["v_t"] = model.action_out_proj(sout[:, -cfg["action_horizon"]:].float())
        # actions after num_steps Euler steps from the fixed noise (KV-cached path)
        out["actions"] = model.sample_actions(imgs, img_masks, tokens, tmask, noise=noise.clone())
    save_file({k: np.ascontiguousarray(v.float().numpy()) for k, v in out.items()}, args.out)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
