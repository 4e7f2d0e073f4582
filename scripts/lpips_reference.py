"""Reference LPIPS values from the ``lpips`` package's own network, for tests/test_lpips.py.

    PYTHONPATH=src .venv/bin/python scripts/lpips_reference.py \
        [--wheel lpips-0.1.4-py3-none-any.whl] [--weights DIR] [--example-images DIR]

writes ``tests/data/lpips_reference.json``: LPIPS (v0.1, AlexNet and VGG-16) of the fixed
image pairs of :func:`reference_pairs`, computed by ``lpips.LPIPS`` itself.

How. ``lpips`` 0.1.4 builds its trunks with ``torchvision.models.alexnet/vgg16`` and
imports torchvision at import; PyPI's torchvision does not import beside the CPU torch
this project pins. So this script registers a stand-in ``torchvision`` module whose
``models.alexnet`` / ``models.vgg16`` return torchvision's ``features`` layout (written out
here, independently of tacimag's network code) loaded from the converted backbone weights
(``lpips_<net>.safetensors`` from ``tacimag fetch-weights lpips --net all``). Everything
else is the package's own code: input scaling, slicing the trunk, channel normalisation,
the linear layers (which ``lpips`` reads itself from its wheel's ``weights/v0.1/<net>.pth``),
the spatial average. The wheel is the pinned one (sha256 checked; downloaded from PyPI
when ``--wheel`` is not given) and is unpacked into a temporary folder, never installed.

``--example-images DIR`` (``ex_ref.png``, ``ex_p0.png``, ``ex_p1.png`` of the
PerceptualSimilarity repository's ``imgs/``) also prints both implementations' distances
ex_ref-ex_p0 and ex_ref-ex_p1, which that repository's ``test_network.py`` prints as
(0.722, 0.138) with AlexNet and torchvision's ImageNet weights.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
import tempfile
import types
import zipfile
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
OUT = REPO / "tests" / "data" / "lpips_reference.json"
IMAGE_SHAPE = (72, 96, 3)  # H x W x 3, the TacRGB aspect ratio (3:4), uint8
PAIR_NAMES = ("identical", "blur", "shift2", "noise", "different")


def _tactile_like(rng: np.random.Generator, shape=IMAGE_SHAPE) -> np.ndarray:
    """A smooth uint8 image (H, W, 3): a colour gradient, shaded bumps and a fine texture."""
    h, w, _ = shape
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    img = np.empty(shape, np.float64)
    base = rng.uniform(60, 160, 3)
    for c in range(3):
        img[..., c] = base[c] + 30 * (xx / w) - 20 * (yy / h)
    for _ in range(4):
        cy, cx = rng.uniform(0.2, 0.8) * h, rng.uniform(0.2, 0.8) * w
        r = rng.uniform(5, 14)
        blob = np.exp(-((yy - cy) ** 2 + (xx - cx) ** 2) / (2 * r * r))
        # a bump lit from one side: brighter on one flank, darker on the other
        light = np.gradient(blob, axis=1) * r
        img += rng.uniform(-60, 60, 3) * blob[..., None] + 80 * light[..., None]
    img += 8 * np.sin(2 * np.pi * (xx / 6.0 + yy / 9.0))[..., None]
    return np.clip(np.round(img), 0, 255).astype(np.uint8)


def _blur(img: np.ndarray) -> np.ndarray:
    """Separable binomial blur [1, 4, 6, 4, 1] / 16, edges replicated."""
    k = np.array([1, 4, 6, 4, 1], np.float64) / 16
    x = img.astype(np.float64)
    for axis in (0, 1):
        pad = [(2, 2) if a == axis else (0, 0) for a in range(3)]
        p = np.pad(x, pad, mode="edge")
        n = x.shape[axis]
        x = sum(k[i] * np.take(p, np.arange(i, i + n), axis=axis) for i in range(5))
    return np.clip(np.round(x), 0, 255).astype(np.uint8)


def _shift(img: np.ndarray, px: int = 2) -> np.ndarray:
    """Content moved ``px`` pixels right; the first columns repeat the edge column."""
    out = np.empty_like(img)
    out[:, px:] = img[:, :-px]
    out[:, :px] = img[:, :1]
    return out


def reference_pairs() -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """The fixed, seeded image pairs ``{name: (a, b)}``, each ``IMAGE_SHAPE`` uint8."""
    rng = np.random.default_rng(20261216)
    a = _tactile_like(rng)
    other = _tactile_like(rng)
    noise = rng.normal(0.0, 40.0, IMAGE_SHAPE)
    noisy = np.clip(np.round(a + noise), 0, 255).astype(np.uint8)
    return {"identical": (a, a.copy()), "blur": (a, _blur(a)), "shift2": (a, _shift(a)),
            "noise": (a, noisy), "different": (a, other)}


def pairs_sha256(pairs: dict[str, tuple[np.ndarray, np.ndarray]]) -> str:
    """sha256 of the pairs' bytes, in :data:`PAIR_NAMES` order (detects a changed RNG)."""
    digest = hashlib.sha256()
    for name in PAIR_NAMES:
        for img in pairs[name]:
            digest.update(np.ascontiguousarray(img).tobytes())
    return digest.hexdigest()


# ---------------------------------------------------------------------------------------
def _torchvision_stand_in(weights_dir: Path) -> types.ModuleType:
    """A ``torchvision`` module with ``models.alexnet`` / ``models.vgg16`` (features only)."""
    import torch.nn as nn

    from tacimag.imagination.lpips_weights import load_lpips_weights

    def alexnet_features():  # torchvision.models.AlexNet().features
        return nn.Sequential(
            nn.Conv2d(3, 64, kernel_size=11, stride=4, padding=2), nn.ReLU(inplace=True),
            nn.MaxPool2d(kernel_size=3, stride=2),
            nn.Conv2d(64, 192, kernel_size=5, padding=2), nn.ReLU(inplace=True),
            nn.MaxPool2d(kernel_size=3, stride=2),
            nn.Conv2d(192, 384, kernel_size=3, padding=1), nn.ReLU(inplace=True),
            nn.Conv2d(384, 256, kernel_size=3, padding=1), nn.ReLU(inplace=True),
            nn.Conv2d(256, 256, kernel_size=3, padding=1), nn.ReLU(inplace=True),
            nn.MaxPool2d(kernel_size=3, stride=2))

    def vgg16_features():  # torchvision.models.vgg16().features (configuration "D")
        layers, c = [], 3
        for v in [64, 64, "M", 128, 128, "M", 256, 256, 256, "M", 512, 512, 512, "M",
                  512, 512, 512, "M"]:
            if v == "M":
                layers.append(nn.MaxPool2d(kernel_size=2, stride=2))
            else:
                layers += [nn.Conv2d(c, v, kernel_size=3, padding=1), nn.ReLU(inplace=True)]
                c = v
        return nn.Sequential(*layers)

    def make(net, build):
        def model(pretrained=True, **_):
            if not pretrained:
                raise ValueError("the stand-in only provides the pretrained trunk")
            holder = nn.Module()
            holder.features = build()
            tensors = load_lpips_weights(net, weights_dir / f"lpips_{net}.safetensors")
            state = {k.removeprefix("features."): v for k, v in tensors.items()
                     if k.startswith("features.")}
            holder.features.load_state_dict(state, strict=True)
            return holder
        return model

    models = types.ModuleType("torchvision.models")
    models.alexnet = make("alex", alexnet_features)
    models.vgg16 = make("vgg", vgg16_features)
    tv = types.ModuleType("torchvision")
    tv.models = models
    return tv


def _unpack_lpips(wheel: Path | None, tmp: Path) -> Path:
    """The pinned lpips wheel's ``lpips/`` package unpacked under ``tmp``; returns ``tmp``."""
    from tacimag.imagination.lpips_weights import LPIPS_ARCHIVES, _download, _local_archives

    if wheel is None:
        wheel = _download(LPIPS_ARCHIVES["lpips"], tmp, progress=False)
    elif "lpips" not in _local_archives([wheel]):
        raise SystemExit(f"{wheel}: not the pinned {LPIPS_ARCHIVES['lpips'].name}")
    with zipfile.ZipFile(wheel) as z:
        for name in z.namelist():
            if name.startswith("lpips/") and not name.endswith("/"):
                target = tmp / name
                target.parent.mkdir(parents=True, exist_ok=True)
                target.write_bytes(z.read(name))
    return tmp


def _to_tensor(img: np.ndarray):
    import torch

    # lpips.im2tensor's scaling: x / 127.5 - 1
    return torch.from_numpy(img.astype(np.float32) / 127.5 - 1.0).permute(2, 0, 1)[None]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--wheel", type=Path, help="local copy of lpips-0.1.4-py3-none-any.whl")
    parser.add_argument("--weights", type=Path, help="folder of lpips_<net>.safetensors "
                                                     "(default: tacimag's weights folder)")
    parser.add_argument("--example-images", type=Path,
                        help="folder with ex_ref.png, ex_p0.png, ex_p1.png to compare too")
    parser.add_argument("--out", type=Path, default=OUT)
    args = parser.parse_args(argv)

    import torch

    from tacimag.imagination import metrics
    from tacimag.imagination.lpips_weights import (
        CONVERTED_SHA256,
        LPIPS_ARCHIVES,
        LPIPS_NETS,
        weights_dir,
    )

    folder = args.weights or weights_dir()
    sys.modules["torchvision"] = _torchvision_stand_in(folder)
    pairs = reference_pairs()
    values: dict[str, dict[str, float]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        sys.path.insert(0, str(_unpack_lpips(args.wheel, Path(tmp))))
        import lpips

        for net in LPIPS_NETS:
            model = lpips.LPIPS(net=net, version="0.1", verbose=False).eval()
            with torch.no_grad():
                values[net] = {name: float(model(_to_tensor(a), _to_tensor(b)).item())
                               for name, (a, b) in pairs.items()}
                ours = {name: metrics.lpips(a, b, net=net, weights=folder /
                                            f"lpips_{net}.safetensors")
                        for name, (a, b) in pairs.items()}
            for name in PAIR_NAMES:
                print(f"{net:4s} {name:9s} lpips {values[net][name]:.6f}  "
                      f"tacimag {ours[name]:.6f}")
            if args.example_images:
                import cv2

                ex = {k: cv2.imread(str(args.example_images / f"{k}.png"))[:, :, ::-1].copy()
                      for k in ("ex_ref", "ex_p0", "ex_p1")}
                with torch.no_grad():
                    ref = [float(model(_to_tensor(ex["ex_ref"]), _to_tensor(ex[k])).item())
                           for k in ("ex_p0", "ex_p1")]
                mine = [metrics.lpips(ex["ex_ref"], ex[k], net=net,
                                      weights=folder / f"lpips_{net}.safetensors")
                        for k in ("ex_p0", "ex_p1")]
                print(f"{net:4s} ex_ref-ex_p0, ex_ref-ex_p1: lpips ({ref[0]:.4f}, {ref[1]:.4f})"
                      f"  tacimag ({mine[0]:.4f}, {mine[1]:.4f})")
    record = {
        "computed_by": "scripts/lpips_reference.py (lpips.LPIPS(net, version='0.1') forward, "
                       "inputs x / 127.5 - 1)",
        "lpips_package": {"file": LPIPS_ARCHIVES["lpips"].name,
                          "sha256": LPIPS_ARCHIVES["lpips"].sha256},
        "weights_tensors_sha256": dict(CONVERTED_SHA256),
        "image_shape": list(IMAGE_SHAPE),
        "pairs_sha256": pairs_sha256(pairs),
        "values": values,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(record, indent=2, sort_keys=True) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
