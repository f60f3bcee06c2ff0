#!/usr/bin/env python3
"""Full-size parity: unimem's pi0.5 against lerobot 0.6.1's, on a checkpoint lerobot itself saved.

Three steps, each its own process so that no two full-size models are ever in memory at once:

    # 1. lerobot's PI05Policy at its default (full) configuration, seeded random init, saved by
    #    lerobot's own save_pretrained in bf16 (as the hub files are), plus seeded inputs.
    python tools/pi05_full_parity.py make --dir /tmp/pi05-full
    # 2. unimem on that file (every output the reference has, with --trace).
    unimem infer --config pi05_base --checkpoint /tmp/pi05-full/model.safetensors \\
        --inputs /tmp/pi05-full/inputs.safetensors --out /tmp/pi05-full/unimem.safetensors --trace
    # 3. lerobot's own forward on the same file and inputs, in float32 on the CPU, then the diff.
    python tools/pi05_full_parity.py reference --dir /tmp/pi05-full
    python tools/pi05_full_parity.py compare --dir /tmp/pi05-full [--json F]

The reference outputs are taken from lerobot's entry points exactly as tools/pi05_torch_parity.py
does at the small sizes (`PI05Pytorch.forward` for the loss and v_t, `sample_actions` for the
actions and the prefix hidden states): that script's `reference` is reused, not rewritten. Nothing is
patched here: at full size lerobot builds its own model. The checkpoint (6.7 GB) is generated, never
committed. Needs the venv of tools/parity-requirements.txt (Python 3.12).
"""
import argparse
import json
import os
import sys
import time

import numpy as np
import torch
from safetensors import safe_open
from safetensors.numpy import load_file as load_np
from safetensors.numpy import save_file

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))


def rss_gb():
    """Peak resident memory of this process so far (Linux ru_maxrss is in KiB)."""
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6


def lerobot_config(dtype):
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.policies.pi05.configuration_pi05 import PI05Config

    # lerobot's defaults are the full pi0.5 (PaliGemma 2B + Gemma 300M expert, 224 px, chunk 50,
    # 32 action dims, 200 tokens); features only name the cameras, they size nothing.
    cams = ["base_0_rgb", "left_wrist_0_rgb", "right_wrist_0_rgb"]
    feats = {f"observation.images.{c}": PolicyFeature(type=FeatureType.VISUAL, shape=(3, 224, 224)) for c in cams}
    feats["observation.state"] = PolicyFeature(type=FeatureType.STATE, shape=(32,))
    return PI05Config(device="cpu", dtype=dtype, input_features=feats,
                      output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(32,))})


def write_inputs(path, cfg, seed):
    """One sample: 3 cameras in [-1, 1], a 48-token prompt padded to the full length, noise,
    target actions and a flow time."""
    rng = np.random.default_rng(seed)
    s = cfg.image_resolution[0]
    length, real = cfg.tokenizer_max_length, 48
    tokens = np.zeros((1, length), np.int64)
    tokens[0, :real] = rng.integers(3, 257152, real)
    masks = np.zeros((1, length), np.uint8)
    masks[0, :real] = 1
    h, d = cfg.chunk_size, cfg.max_action_dim
    save_file({
        "images": rng.uniform(-1, 1, (1, 3, 3, s, s)).astype(np.float32),
        "image_masks": np.ones((1, 3), np.uint8),
        "tokens": tokens,
        "token_masks": masks,
        "noise": rng.standard_normal((1, h, d)).astype(np.float32),
        "actions": rng.standard_normal((1, h, d)).astype(np.float32),
        "t": np.array([0.6], np.float32),
    }, path)


def cmd_make(args):
    from lerobot.policies.pi05.modeling_pi05 import PI05Policy

    os.makedirs(args.dir, exist_ok=True)
    torch.manual_seed(args.seed)
    t0 = time.perf_counter()
    cfg = lerobot_config("bfloat16")
    policy = PI05Policy(cfg)
    n = sum(p.numel() for p in policy.parameters())
    t1 = time.perf_counter()
    policy.save_pretrained(args.dir)
    write_inputs(os.path.join(args.dir, "inputs.safetensors"), cfg, args.seed)
    dtypes = {}
    with safe_open(os.path.join(args.dir, "model.safetensors"), "pt") as f:
        for k in f.keys():
            dt = str(f.get_slice(k).get_dtype())
            dtypes[dt] = dtypes.get(dt, 0) + 1
    print(f"lerobot PI05Policy: {n:,} parameters, built in {t1 - t0:.0f} s, saved in "
          f"{time.perf_counter() - t1:.0f} s to {args.dir} (tensors by dtype: {dtypes}); peak RSS {rss_gb():.1f} GB")


def cmd_reference(args):
    from lerobot.policies.pi05.modeling_pi05 import PI05Pytorch
    from pi05_torch_parity import reference

    t0 = time.perf_counter()
    cfg = lerobot_config("float32")
    model = PI05Pytorch(cfg).eval()
    pw = model.paligemma_with_expert
    for sub in (pw.paligemma.model.language_model, pw.gemma_expert.model, pw.paligemma.model.vision_tower):
        sub.config._attn_implementation = "eager"
    # Tensor by tensor into the f32 model, so the file is never held whole beside it.
    params = dict(model.named_parameters())
    params.update(dict(model.named_buffers()))
    seen = set()
    with safe_open(os.path.join(args.dir, "model.safetensors"), "pt") as f:
        for k in f.keys():
            name = k.removeprefix("model.")
            if name not in params:
                raise SystemExit(f"model.safetensors: `{k}` is not a parameter of lerobot's PI05Pytorch")
            with torch.no_grad():
                params[name].copy_(f.get_tensor(k).to(params[name].dtype))
            seen.add(name)
    missing = [k for k in dict(model.named_parameters()) if k not in seen and not k.endswith("lm_head.weight")]
    if missing:
        raise SystemExit(f"model.safetensors lacks {missing[:5]} ({len(missing)} in all)")
    t1 = time.perf_counter()
    depth = pw.paligemma.config.text_config.num_hidden_layers
    out = reference({"gemma": {"depth": depth}}, model, os.path.join(args.dir, "inputs.safetensors"))
    path = os.path.join(args.dir, "reference_torch.safetensors")
    save_file({k: np.ascontiguousarray(v.float().numpy()) for k, v in out.items()}, path)
    print(f"lerobot f32: loaded in {t1 - t0:.0f} s, forward + sample_actions in {time.perf_counter() - t1:.0f} s, "
          f"peak RSS {rss_gb():.1f} GB; wrote {path}")


def cmd_compare(args):
    want = load_np(os.path.join(args.dir, "reference_torch.safetensors"))
    got = load_np(os.path.join(args.dir, args.unimem))
    rows = []
    for name in sorted(want, key=lambda k: (k.rsplit("_", 1)[0], int(k.rsplit("_", 1)[1]) if k[-1].isdigit() else -1)):
        if name not in got:
            raise SystemExit(f"{args.unimem} lacks `{name}`")
        w, g = want[name].astype(np.float64), got[name].astype(np.float64)
        if w.shape != g.shape:
            raise SystemExit(f"`{name}`: shape {g.shape} in unimem, {w.shape} in lerobot")
        err = float(np.abs(g - w).max())
        # The tests' tolerance: max |diff| against max(1, max |ref|).
        scale = max(1.0, float(np.abs(w).max()))
        rows.append({"tensor": name, "shape": list(w.shape), "max_abs_diff": err, "max_abs_ref": float(np.abs(w).max()),
                     "rel": err / scale})
    width = max(len(r["tensor"]) for r in rows)
    print(f"{'tensor':<{width}}  {'shape':<16} {'max|diff|':>10} {'max|ref|':>10} {'rel':>10}")
    for r in rows:
        print(f"{r['tensor']:<{width}}  {str(tuple(r['shape'])):<16} {r['max_abs_diff']:>10.2e} "
              f"{r['max_abs_ref']:>10.3g} {r['rel']:>10.2e}")
    if args.json:
        with open(args.json + ".tmp", "w") as f:
            json.dump(rows, f, indent=1)
        os.replace(args.json + ".tmp", args.json)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    m = sub.add_parser("make", help="lerobot's full PI05Policy, random init, save_pretrained (bf16) + inputs")
    m.add_argument("--dir", required=True)
    m.add_argument("--seed", type=int, default=0)
    r = sub.add_parser("reference", help="lerobot's f32 forward on DIR/model.safetensors and DIR/inputs.safetensors")
    r.add_argument("--dir", required=True)
    r.add_argument("--threads", type=int, default=0)
    c = sub.add_parser("compare", help="worst differences per tensor, unimem against lerobot")
    c.add_argument("--dir", required=True)
    c.add_argument("--unimem", default="unimem.safetensors", help="unimem infer --out, in DIR")
    c.add_argument("--json")
    args = ap.parse_args()
    if getattr(args, "threads", 0):
        torch.set_num_threads(args.threads)
    {"make": cmd_make, "reference": cmd_reference, "compare": cmd_compare}[args.cmd](args)


if __name__ == "__main__":
    main()
