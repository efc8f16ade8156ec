#!/usr/bin/env python3
"""Builds small randomly initialised VGGT and MegaLoc models from the upstream classes and saves
each as a whole pickled module (`torch.save(model)`), for `scripts/check_exports.sh`.

They have the upstream architectures' operators, shapes and pre/post-processing (DINOv2
backbones with registers and antialiased position-embedding resizing, RoPE, alternating
attention, the camera head's iterative refinement, the DPT head; MegaLoc's ViT-B/14 and SALAD
aggregation), only fewer and narrower layers, so the project's export scripts meet what they
meet with the real weights in minutes on a CPU. Nothing here is trained: the outputs are
arbitrary, which is all a comparison of two runtimes needs.

Usage (with the upstream sources on PYTHONPATH):
    tiny_upstream.py vggt OUT.pt [--seed N]
    tiny_upstream.py megaloc OUT.pt [--seed N]
"""

import argparse

import torch


def tiny_vggt():
    from vggt.heads.dpt_head import DPTHead
    from vggt.models.aggregator import Aggregator
    from vggt.models.vggt import VGGT

    embed = 384  # ViT-S/14, which `dinov2_vits14_reg` builds
    model = VGGT(embed_dim=embed, enable_point=False, enable_track=False)
    # Four alternating frame/global blocks instead of 24, every one of them cached for the head.
    model.aggregator = Aggregator(
        embed_dim=embed, depth=4, num_heads=6, patch_embed="dinov2_vits14_reg", cached_layer_indices=(0, 1, 2, 3)
    )
    model.depth_head = DPTHead(
        dim_in=2 * embed,
        output_dim=2,
        activation="exp",
        conf_activation="expp1",
        features=64,
        out_channels=[32, 64, 128, 128],
        intermediate_layer_idx=[0, 1, 2, 3],
    )
    # Untrained, the camera head's field-of-view ReLU is as likely to give 0 as not; a bias
    # like a trained model's (~55 degrees) keeps the intrinsics finite, as they are in use.
    with torch.no_grad():
        last = model.camera_head.pose_branch.fc2
        last.bias[7:9] += 0.25  # four refinement steps add up to ~1 rad
        # Translations and rotations large enough that a pose error shows.
        last.weight[:7] *= 20.0
    return model


def tiny_megaloc():
    import megaloc_model

    # The published architecture (ViT-B/14 backbone, 64 x 256 SALAD clusters + 256 token):
    # small enough already (~90 M parameters) and its descriptor size is part of the contract.
    return megaloc_model.MegaLoc()


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("which", choices=["vggt", "megaloc"])
    p.add_argument("out")
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args()
    torch.manual_seed(a.seed)
    model = (tiny_vggt if a.which == "vggt" else tiny_megaloc)().eval()
    params = sum(t.numel() for t in model.parameters())
    torch.save(model, a.out)
    print(f"{a.out}: {a.which} from the upstream classes, {params / 1e6:.1f} M parameters, seed {a.seed}")


if __name__ == "__main__":
    main()
