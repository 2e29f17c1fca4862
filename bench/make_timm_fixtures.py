"""Golden fixtures from real timm (run where timm is installed, e.g. the GPU machine with timm 1.0.29).

Builds tiny timm VisionTransformers in the two layouts OpenVLA uses, with random weights:
  - DINOv2-reg4 style: class token, 4 register tokens, no_embed_class pos embed, LayerScale, exact GELU
  - SigLIP style: no class token, MAP head (global_pool='map'), exact GELU (timm's default act_layer)
and writes, per model, into tests/fixtures/port/:
  timm_<name>.safetensors   the state dict (timm key names)
  timm_<name>_io.npz        images [2, 28, 28, 3] in [0, 1] (NHWC, before normalisation), the normalised
                            NCHW pixels fed to timm, `tokens` = forward_features, `pooled` = forward_head(pre_logits)
                            (SigLIP only), and the constructor kwargs as JSON
All files together stay well under 2 MB. tests/test_port_timm.py checks the port against them.

    python bench/make_timm_fixtures.py [--out tests/fixtures/port]
"""
from __future__ import annotations

import argparse
import json
import pathlib

import numpy as np
import torch
from safetensors.torch import save_file

MODELS = {
    "dinov2_reg4": dict(img_size=28, patch_size=7, embed_dim=32, depth=2, num_heads=2, mlp_ratio=2.0,
                        class_token=True, reg_tokens=4, no_embed_class=True, init_values=1e-5, num_classes=0,
                        global_pool="token"),
    "siglip": dict(img_size=28, patch_size=7, embed_dim=48, depth=2, num_heads=2, mlp_ratio=2.0, class_token=False,
                   reg_tokens=0, no_embed_class=False, num_classes=0, global_pool="map"),
}
PIXEL_NORM = {"dinov2_reg4": ((0.485, 0.456, 0.406), (0.229, 0.224, 0.225)), "siglip": ((0.5,) * 3, (0.5,) * 3)}


def main(argv=None):
    import timm
    from timm.models.vision_transformer import VisionTransformer

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", default=str(pathlib.Path(__file__).resolve().parent.parent / "tests/fixtures/port"))
    args = parser.parse_args(argv)
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    for name, kwargs in MODELS.items():
        model = VisionTransformer(**kwargs).eval()
        with torch.no_grad():  # weights at a scale where a porting mistake shows (timm's inits are ~0)
            for pname, param in model.named_parameters():
                noise = torch.randn_like(param) * 0.1
                gain = param.ndim == 1 and pname.endswith(("norm1.weight", "norm2.weight", "norm.weight", "gamma"))
                param.copy_(1.0 + noise if gain else noise)
        images = rng.uniform(size=(2, 28, 28, 3)).astype(np.float32)
        mean, std = (np.asarray(v, np.float32) for v in PIXEL_NORM[name])
        pixels = torch.from_numpy((images - mean) / std).permute(0, 3, 1, 2).contiguous()
        with torch.no_grad():
            tokens = model.forward_features(pixels)
            io = dict(images=images, pixels=pixels.numpy(), tokens=tokens.numpy(),
                      kwargs=np.asarray(json.dumps(kwargs)), timm_version=np.asarray(timm.__version__))
            if kwargs["global_pool"] == "map":
                io["pooled"] = model.forward_head(tokens, pre_logits=True).numpy()
        save_file({k: v.contiguous() for k, v in model.state_dict().items()}, str(out / f"timm_{name}.safetensors"))
        np.savez(out / f"timm_{name}_io.npz", **io)
        print(f"wrote {out}/timm_{name}.safetensors and _io.npz ({sorted(model.state_dict())[:4]} ...)")


if __name__ == "__main__":
    main()
