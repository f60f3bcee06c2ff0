#!/usr/bin/env python3
"""CPU time of one LoRA training step of lerobot 0.6.1's PyTorch pi0.5 (`PI05Pytorch`): the
flow-matching loss (`PI05Pytorch.forward`, mean), backward, global-norm clipping and AdamW over
the trainable parameters only. The peer of examples/train_step.rs (benchmarks/train_step_vs_torch.sh).

    python tools/train_step_torch.py --config configs/pi05_mid.json --threads 2 --batch 4 --steps 5

The model is built from the preset JSON by tools/pi05_torch_parity.py's `build` (random init).
LoRA is peft's (`inject_adapter_in_model`), not lerobot's: lerobot 0.6.1's pi05 PEFT defaults
(`_get_default_peft_targets`) adapt only the expert's q/v and replace the projections, which is
not the reference setup. Here, as in unimem's `LoraConfig::default()` (openpi gemma_2b_lora /
gemma_300m_lora): r16/α16 on the PaliGemma LM's q, k, v, o, gate, up, down, r32/α32 on the
expert's, no dropout; SigLIP, the projector and the action/time projections train fully;
embeddings, norms and the adaRMS modulations stay frozen. Needs `pip install peft` in the venv
of tools/parity-requirements.txt.
"""
import argparse
import json
import os
import statistics
import sys
import time

import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from pi05_torch_parity import build  # noqa: E402

PROJ = r"self_attn\.(q|k|v|o)_proj|mlp\.(gate|up|down)_proj"
LLM = r"paligemma_with_expert\.paligemma\.model\.language_model\.layers\.\d+\."
EXPERT = r"paligemma_with_expert\.gemma_expert\.model\.layers\.\d+\."
FULL = ("paligemma_with_expert.paligemma.model.vision_tower.",
        "paligemma_with_expert.paligemma.model.multi_modal_projector.",
        "action_in_proj.", "action_out_proj.", "time_mlp_in.", "time_mlp_out.")


def add_lora(model):
    try:
        from peft import LoraConfig, inject_adapter_in_model
    except ImportError:
        raise SystemExit("peft is missing: .venv-parity312/bin/pip install peft")
    # One config, two ranks: peft's rank/alpha patterns pick the expert's r32/α32 by name.
    cfg = LoraConfig(r=16, lora_alpha=16, lora_dropout=0.0, bias="none",
                     target_modules=rf"({LLM}|{EXPERT})({PROJ})",
                     rank_pattern={r"gemma_expert\..*": 32}, alpha_pattern={r"gemma_expert\..*": 32})
    model = inject_adapter_in_model(cfg, model)
    for name, p in model.named_parameters():
        p.requires_grad = "lora_" in name or name.startswith(FULL)
    return model


def synthetic_batch(cfg, b, seed=2):
    """The shapes and mask pattern of unimem's `synthetic_inputs`: sample i drops camera
    (i + 2) % cams and has i + 2 padding tokens (values do not change the work)."""
    g = torch.Generator().manual_seed(seed)
    s, nc, l = cfg["siglip"]["image_size"], cfg["num_cameras"], cfg["max_token_len"]
    h, ad = cfg["action_horizon"], cfg["expert"]["action_dim"]
    imgs = [torch.rand(b, 3, s, s, generator=g) * 2 - 1 for _ in range(nc)]
    img_masks = [torch.tensor([nc == 1 or c != (i + 2) % nc for i in range(b)]) for c in range(nc)]
    tokens = torch.randint(3, cfg["gemma"]["vocab"], (b, l), generator=g)
    real = [min(max(l - 2 - i, 1), l) for i in range(b)]
    tmask = torch.tensor([[j < real[i] for j in range(l)] for i in range(b)])
    tokens = tokens * tmask
    actions = torch.randn(b, h, ad, generator=g)
    noise = torch.randn(b, h, ad, generator=g)
    t = torch.distributions.Beta(1.5, 1.0).sample((b,)) * 0.999 + 0.001
    return imgs, img_masks, tokens, tmask, actions, noise, t


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--config", required=True)
    ap.add_argument("--threads", type=int, default=0)
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--steps", type=int, default=5)
    ap.add_argument("--warmup", type=int, default=2)
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    cfg = json.load(open(args.config))
    name = os.path.basename(args.config).removesuffix(".json").removeprefix("pi05_")
    _, model = build(cfg, None)
    model = add_lora(model).train()
    params = [p for p in model.parameters() if p.requires_grad]
    n_lora = sum(1 for n, _ in model.named_modules() if n.endswith(".lora_A.default"))
    # The LM heads (the expert's at lerobot's full 257152 vocab) never run in pi0.5; unimem has none.
    total = sum(p.numel() for n, p in model.named_parameters() if "lora_" not in n and "lm_head" not in n)
    print(f"{name}: params {total} total, trainable {sum(p.numel() for p in params)} ({n_lora} adapted "
          f"matrices), batch {args.batch}, {torch.get_num_threads()} threads")
    opt = torch.optim.AdamW(params, lr=2.5e-5, betas=(0.9, 0.95), eps=1e-8, weight_decay=1e-10)
    imgs, img_masks, tokens, tmask, actions, noise, t = synthetic_batch(cfg, args.batch)
    phases, steps = [[], [], []], []
    for step in range(args.warmup + args.steps):
        t0 = time.perf_counter()
        loss = model.forward(imgs, img_masks, tokens, tmask, actions, noise, t).mean()
        last = loss.item()
        t1 = time.perf_counter()
        loss.backward()
        t2 = time.perf_counter()
        torch.nn.utils.clip_grad_norm_(params, 1.0)
        opt.step()
        opt.zero_grad(set_to_none=True)
        t3 = time.perf_counter()
        if step >= args.warmup:
            for v, d in zip(phases, (t1 - t0, t2 - t1, t3 - t2)):
                v.append(d * 1e3)
            steps.append((t3 - t0) * 1e3)
    med = statistics.median_high
    print(f"{name}: split (medians): forward {med(phases[0]):.1f} ms, backward {med(phases[1]):.1f} ms, "
          f"optimizer {med(phases[2]):.1f} ms; last loss {last:.4f}")
    print(f"{name}: train step median {med(steps):.2f} ms (min {min(steps):.2f}, max {max(steps):.2f}, "
          f"{len(steps)} steps after {args.warmup} warm-up)")


if __name__ == "__main__":
    main()
