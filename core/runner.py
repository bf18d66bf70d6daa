"""Run the chain over EXR files on disk: check the sequence, read, run, write results atomically."""
from __future__ import annotations

from pathlib import Path
from typing import Callable, Optional

import OpenEXR

from .config import SSSRConfig
from .errors import SSSRInputError
from .io.exr import EXR_MAGIC, write_layers
from .io.files import write_json
from .io.frame import read_frame
from .pipeline import SequenceState, check_sequence, run_frame, warm_up

DEBUG_LAYERS = ("TileClass", "RaysPerPixel", "Confidence", "HitDistance", "Variance")


def output_paths(out_dir, src) -> tuple[Path, Path]:
    stem = Path(src).name
    if stem.lower().endswith(".exr"):
        stem = stem[:-4]
    return Path(out_dir) / f"{stem}.sssr.exr", Path(out_dir) / f"{stem}.sssr.json"


def header_meta(path) -> tuple[str, int, int, int]:
    """(path, frame, width, height) from the header only (cheap), for the sequence check."""
    path = str(path)
    try:
        with open(path, "rb") as fh:
            if fh.read(4) != EXR_MAGIC:
                raise SSSRInputError(f"{path} is not an OpenEXR file; give the multilayer EXR the SSSR add-on renders.")
        with OpenEXR.File(path, header_only=True) as f:
            h = dict(f.parts[0].header)  # the binding's header is gone once the file closes
            dw = h["dataWindow"]
            w, hh = int(dw[1][0] - dw[0][0] + 1), int(dw[1][1] - dw[0][1] + 1)
    except SSSRInputError:
        raise
    except OSError as e:
        raise SSSRInputError(f"{path}: cannot be opened ({e.strerror}).") from None
    except Exception:
        raise SSSRInputError(f"{path} is truncated or corrupt and cannot be read; render it again.") from None
    return path, int(h.get("sssrFrame", h.get("Frame", 0)) or 0), w, hh


def expected_summary(preset_name: str, width: int, height: int) -> dict | None:
    """What the accuracy study measured for this preset (docs/accuracy.md), scaled to this size."""
    from .expectations import expected_for_preset
    e = expected_for_preset(preset_name)
    if e is None:
        return None
    out = {"preset": preset_name, "study": e.get("study"), "rmse_band": e.get("rmse_band"),
           "psnr_band_db": e.get("psnr_band_db"), "ssim_band": e.get("ssim_band"),
           "source": "docs/accuracy.md (analytic scenes; error over glossy pixels)"}
    if e.get("ms_per_megapixel"):
        out["ms_per_frame_estimate"] = round(e["ms_per_megapixel"] * width * height / 1e6, 1)
    return out


def run_files(paths, out_dir, cfg: SSSRConfig, *, preset_name: str = "custom",
              progress: Optional[Callable[[int, int, dict], None]] = None,
              state: SequenceState = SequenceState(), log: Optional[Callable[[str], None]] = None) -> list[Path]:
    metas = [header_meta(p) for p in paths]
    check_sequence(metas)
    if log is not None:
        log("preparing the SSSR kernels (Numba compiles them on the first run, about a minute; then cached)")
    warm_s = warm_up(cfg)
    if log is not None:
        log(f"kernels ready in {warm_s:.1f} s")
    outs = []
    for i, p in enumerate(paths):
        frame = read_frame(p, radiance_clamp=cfg.radiance_clamp)
        res = run_frame(frame, cfg, state)
        state = res.state
        exr_path, json_path = output_paths(out_dir, p)
        header = frame.camera.to_header()
        header["sssrFrame"] = int(frame.frame_number)
        write_layers(exr_path, res.layers, header)
        report = dict(res.report)
        report["preset"] = preset_name
        report["expected_from_study"] = expected_summary(preset_name, frame.width, frame.height)
        report["kernel_warmup_s"] = round(warm_s, 3) if i == 0 else 0.0
        report["config"] = cfg.to_dict()
        report["output"] = str(exr_path)
        write_json(json_path, report)
        outs.append(exr_path)
        if progress is not None:
            progress(i, len(paths), report)
    return outs
