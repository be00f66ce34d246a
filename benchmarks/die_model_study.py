"""Why the die's learned predictor fails to plan: a held-out study of its predictions.

Runs the die model on held-out episodes of its own dataset (the validation split that
training made with the checkpoint's ``val_fraction`` and ``seed``), each episode cut like a
training window: context = frames 0..C-1, actions 0..C+T-2, the model predicts frames
C..C+T-1 (T = the training horizon, 15 for the die). It measures:

1. per-step MSE at the model's size (24x32) against copying the last context frame, for all
   episodes and split by "tip" episodes (the top face at the last predicted frame differs
   from the one at the last context frame) and the others;
2. a nearest-neighbour face classifier (bank = contact frames of TRAINING episodes,
   labelled by ``truth_die_face``) scored on held-out true frames at 48x64, on the same
   frames area-downsampled to 24x32, and on the model's predicted frames: does the model's
   resolution keep the numeral, and do the predictions show the right face after a tip?
3. the direction and length of the imprint's motion from the last context frame to the
   predicted frames (pressure centroid of the difference to a no-contact background,
   computed the same way on predicted and true 24x32 frames);
4. blur and motion: per-step high-frequency energy (mean squared Laplacian) of predicted vs
   true frames, how much the predicted frames change from the last context frame compared
   with the truth, and the model's own compositing masks (moved previous frame, first frame,
   generated image) inside the imprint.

Usage (from the repository root)::

    python benchmarks/die_model_study.py [--episodes 300] [--model PATH] [--data PATH] [--out PATH.json]
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from tactile_studio.bench.die_faces import CROP_PX, FLOOR_FRAC, FaceClassifier, area, to_float
from tactile_studio.data.dataset import split_episodes
from tactile_studio.data.episodes import EpisodeStore
from tactile_studio.model.checkpoint import load_predictor, read_checkpoint, resolve_model
from tactile_studio.model.layers import base_grid
from tactile_studio.model.predictor import TactilePredictor
from tactile_studio.rig.images import pressure_centroid_px

DEFAULT_MODEL = Path("recordings/models/die-bench/model.pt")
DEFAULT_DATA = Path("recordings/datasets/die-bench")
DEFAULT_OUT = Path("/tmp/die_model_study.json")
MIN_DISPLACEMENT_PX = 0.5  # 24x32 px: shorter true imprint motions have no direction to compare


# ----------------------------------------------------------------------------- data


@dataclass
class Episodes:
    """Arrays of several episodes stacked: E episodes of L frames."""

    index: np.ndarray  # (E,) episode numbers
    images: np.ndarray  # (E, L, 48, 64, 3) uint8
    actions: np.ndarray  # (E, L-1, 3) mm
    face: np.ndarray  # (E, L) top face per frame
    contact: np.ndarray  # (E, L) bool
    centroid_mm: np.ndarray  # (E, L, 2) truth pressure centroid, NaN = none


def load_episodes(store: EpisodeStore, indices: list[int]) -> Episodes:
    """Read (and validate) the given episodes of a die dataset."""
    parts: dict[str, list] = {"images": [], "actions": [], "face": [], "contact": [], "centroid_mm": []}
    for i in indices:
        ep = store.read(i)
        if "truth_die_face" not in ep.optional:
            raise SystemExit(f"episode {i} of {store.root} has no truth_die_face: this study needs a die dataset")
        parts["images"].append(ep.images)
        parts["actions"].append(ep.actions)
        parts["face"].append(ep.optional["truth_die_face"].astype(np.int64))
        parts["contact"].append(ep.contact.astype(bool))
        parts["centroid_mm"].append(ep.optional.get("truth_centroid", np.full((len(ep.images), 2), np.nan)))
    return Episodes(np.asarray(indices), **{k: np.stack(v) for k, v in parts.items()})


def held_out_split(model_path: Path, store: EpisodeStore) -> tuple[list[int], list[int], dict]:
    """(train, validation) episode indices exactly as the checkpoint's training split them.

    The split is :func:`split_episodes` over the dataset's episode indices with the
    ``val_fraction`` and ``seed`` of the checkpoint's training config (0.1 and 0, the
    defaults, for an exported model that carries no training state).
    """
    payload = read_checkpoint(model_path)
    train_cfg = (payload.get("training") or {}).get("train_config") or {}
    val_fraction = float(train_cfg.get("val_fraction", 0.1))
    seed = int(train_cfg.get("seed", 0))
    manifest = payload.get("dataset") or {}
    meta = store.meta.to_json()
    mismatch = [k for k in ("rig", "task", "episodes", "seed") if k in manifest and manifest[k] != meta.get(k)]
    train, val = split_episodes(store.indices(), val_fraction, seed)
    info = {"val_fraction": val_fraction, "seed": seed, "from_checkpoint": bool(train_cfg),
            "train_episodes": len(train), "val_episodes": len(val), "manifest_mismatch": mismatch}
    return train, val, info


def estimate_background(store: EpisodeStore, train: list[int], episodes: int = 800) -> tuple[torch.Tensor, str]:
    """(3, 48, 64) no-contact background: the per-pixel median of training frames without contact.

    Single no-contact frames still carry the gel's fading imprint of the last contact; their
    median over many episodes (imprints at different places) does not. Falls back to the
    median of all frames when fewer than 50 frames without contact are found.
    """
    eps = load_episodes(store, train[:episodes])
    free = eps.images[~eps.contact]
    if len(free) >= 50:
        return to_float(np.median(free, axis=0).astype(np.uint8)[None])[0], \
            f"median of {len(free)} no-contact frames of {len(eps.index)} training episodes"
    frames = eps.images.reshape(-1, *eps.images.shape[2:])
    return to_float(np.median(frames, axis=0).astype(np.uint8)[None])[0], \
        f"median of all {len(frames)} frames of {len(eps.index)} training episodes (too few without contact)"


# ----------------------------------------------------------------------------- predictions


@dataclass
class Rollout:
    """The model's predictions for a set of episodes, with its internals."""

    pred: torch.Tensor  # (E, T, 3, h, w)
    masks: torch.Tensor  # (E, T, 3, h, w): weights of the moved previous frame, the static last context frame, the generated image
    flow_px: torch.Tensor  # (E, T, h, w) flow magnitude, model pixels
    generated: torch.Tensor  # (E, T, 3, h, w) the generated image


def _latent_internals(model: TactilePredictor, fields: torch.Tensor, gen: torch.Tensor, b: int, t: int):
    """Masks, flow and generated image from the latent core's raw decoder outputs (time-major rows)."""
    cfg, core = model.config, model.core
    h, w = cfg.model_size
    gh, gw = cfg.flow_grid
    up = (fields.reshape(t * b * 5, gh * gw) @ core.upsample).view(t, b, 5, h, w)
    masks = torch.softmax(up[:, :, 2:], dim=2)
    flow = cfg.max_flow_px * torch.tanh(up[:, :, :2] / cfg.max_flow_px)
    return (masks.transpose(0, 1), flow.norm(dim=2).transpose(0, 1),
            gen.view(t, b, 3, h, w).transpose(0, 1))


@torch.no_grad()
def predict(model: TactilePredictor, eps: Episodes, horizon: int, batch: int = 64) -> Rollout:
    """Predict frames C..C+horizon-1 of every episode from its first C frames and its actions."""
    c = model.context_frames
    captured: dict[str, torch.Tensor] = {}
    latent = model.config.core == "latent"
    hooks = []
    if latent:  # the decoder heads run once per rollout on all (step, sample) rows
        hooks = [model.core.fields.register_forward_hook(lambda m, i, o: captured.__setitem__("fields", o)),
                 model.core.generated.register_forward_hook(lambda m, i, o: captured.__setitem__("gen", o))]
    out: dict[str, list] = {"pred": [], "masks": [], "flow": [], "gen": []}
    try:
        for i0 in range(0, len(eps.index), batch):
            sl = slice(i0, i0 + batch)
            context = to_float(eps.images[sl, :c])
            actions = torch.from_numpy(eps.actions[sl, : c - 1 + horizon]).float()
            pred = model.predict(context, actions)
            out["pred"].append(pred)
            if latent:
                masks, flow, gen = _latent_internals(model, captured["fields"], torch.sigmoid(captured["gen"]),
                                                     pred.shape[0], horizon)
                out["masks"].append(masks)
                out["flow"].append(flow)
                out["gen"].append(gen)
    finally:
        for hook in hooks:
            hook.remove()
    pred = torch.cat(out["pred"])
    nan = torch.full_like(pred, float("nan"))
    return Rollout(pred, torch.cat(out["masks"]) if latent else nan,
                   torch.cat(out["flow"]) if latent else nan[:, :, 0], torch.cat(out["gen"]) if latent else nan)


# ----------------------------------------------------------------------------- 1. per-step error


def per_sample_mse(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """(E, T, 3, h, w) x2 -> (E, T) mean squared error per frame."""
    return ((a - b) ** 2).mean(dim=(2, 3, 4))


def error_table(pred: torch.Tensor, truth: torch.Tensor, last: torch.Tensor, groups: dict[str, np.ndarray]) -> dict:
    """Per-step MSE of the model and of copying the last context frame, per episode group."""
    model_mse = per_sample_mse(pred, truth).numpy()
    copy_mse = per_sample_mse(last[:, None].expand_as(truth), truth).numpy()
    table = {}
    for name, sel in groups.items():
        m, cp = model_mse[sel].mean(0), copy_mse[sel].mean(0)
        table[name] = {"episodes": int(sel.sum()), "model": m.tolist(), "copy_last": cp.tolist(),
                       "ratio": (m / cp).tolist()}
    return table


# ----------------------------------------------------------------------------- 2. face classifier


def gaussian_blur(frames: torch.Tensor, sigma: float) -> torch.Tensor:
    """(N, 3, h, w) blurred by a Gaussian of ``sigma`` pixels (reflect padding)."""
    radius = max(1, int(math.ceil(3 * sigma)))
    x = torch.arange(-radius, radius + 1, dtype=frames.dtype)
    k = torch.exp(-0.5 * (x / sigma) ** 2)
    k = k / k.sum()
    ch = frames.shape[1]
    out = F.conv2d(F.pad(frames, (radius, radius, 0, 0), mode="reflect"), k.view(1, 1, 1, -1).expand(ch, 1, 1, -1),
                   groups=ch)
    return F.conv2d(F.pad(out, (0, 0, radius, radius), mode="reflect"), k.view(1, 1, -1, 1).expand(ch, 1, -1, 1),
                    groups=ch)


def matched_blur(true: torch.Tensor, pred: torch.Tensor) -> tuple[float, torch.Tensor]:
    """The Gaussian sigma (of a grid) that gives the (N, 3, h, w) true frames the predicted frames'
    mean Laplacian energy, and the true frames blurred by it: a blur-only control."""
    target = float(laplacian_energy(pred[:, None]).mean())
    best = min((abs(math.log(float(laplacian_energy(gaussian_blur(true, s)[:, None]).mean()) / target)), s)
               for s in (0.5, 0.75, 1.0, 1.25, 1.5, 2.0, 2.5, 3.0, 4.0))[1]
    return best, gaussian_blur(true, best)


def build_classifier(store: EpisodeStore, train: list[int], background: torch.Tensor, model_size,
                     limit: int | None, chunk: int = 200) -> FaceClassifier:
    """A classifier whose bank is every contact frame of the (first ``limit``) training episodes."""
    clf = FaceClassifier(background, model_size)
    chosen = train if limit is None else train[:limit]
    for i0 in range(0, len(chosen), chunk):
        eps = load_episodes(store, chosen[i0:i0 + chunk])
        clf.add(to_float(eps.images[eps.contact]), torch.from_numpy(eps.face[eps.contact]))
    return clf


def accuracy(pred: np.ndarray, truth: np.ndarray, sel: np.ndarray) -> dict:
    """{"acc": share correct among the selected, "n": how many selected}."""
    n = int(sel.sum())
    return {"acc": float((pred[sel] == truth[sel]).mean()) if n else float("nan"), "n": n}


def face_study(clf: FaceClassifier, eps: Episodes, roll: Rollout, tip: np.ndarray, steps: list[int],
               model_size, c: int) -> dict:
    """Face accuracy on true 48x64, true 24x32 and predicted frames, and how often predictions miss tips.

    ``c`` is the number of context frames: predicted step k is frame c-1+k.
    """
    n_frames = eps.face.shape[1]
    frames = to_float(eps.images.reshape(-1, *eps.images.shape[2:]))
    labels = eps.face.reshape(-1)
    contact = eps.contact.reshape(-1)
    tip_frames = np.repeat(tip, n_frames)
    full = clf.classify(frames[contact], "full")
    low = clf.classify(area(frames[contact], model_size), "model")
    lab, tipc = labels[contact], tip_frames[contact]
    result: dict = {"all_frames": {
        "true_48x64": {"all": accuracy(full, lab, np.ones_like(lab, bool)), "tip_episodes": accuracy(full, lab, tipc),
                       "faces_not_20": accuracy(full, lab, lab != 20)},
        "true_24x32": {"all": accuracy(low, lab, np.ones_like(lab, bool)), "tip_episodes": accuracy(low, lab, tipc),
                       "faces_not_20": accuracy(low, lab, lab != 20)},
        "majority_face": int(np.bincount(clf.labels.numpy()).argmax()),
        "majority_acc": float((lab == np.bincount(clf.labels.numpy()).argmax()).mean()),
    }}
    last_face = eps.face[:, c - 1]
    per_step = {}
    labels_by_step = {}
    for k in steps:
        frame = c - 1 + k
        truth, cont = eps.face[:, frame], eps.contact[:, frame]
        true48 = clf.classify(to_float(eps.images[:, frame]), "full")
        true24 = clf.classify(area(to_float(eps.images[:, frame]), model_size), "model")
        predicted = clf.classify(roll.pred[:, k - 1], "model")
        labels_by_step[k] = (true48, true24, predicted)
        row = {}
        for name, guess in (("true_48x64", true48), ("true_24x32", true24), ("predicted_24x32", predicted),
                            ("no_tip_guess", last_face)):
            row[name] = {"all": accuracy(guess, truth, cont), "tip_episodes": accuracy(guess, truth, cont & tip)}
        per_step[k] = row
    result["per_step"] = per_step
    final = max(steps)
    frame = c - 1 + final
    sel = tip & eps.contact[:, frame]
    truth = eps.face[:, frame]
    sigma, blurred = matched_blur(area(to_float(eps.images[:, frame]), model_size), roll.pred[:, final - 1])
    blurred_faces = clf.classify(blurred, "model")
    result["blur_control"] = {
        "step": final, "sigma_px_at_24x32": sigma,
        "what": "true 24x32 frames blurred by a Gaussian to the predictions' Laplacian energy, then classified",
        "all": accuracy(blurred_faces, truth, eps.contact[:, frame]), "tip_episodes": accuracy(blurred_faces, truth, sel)}
    last24 = clf.classify(area(to_float(eps.images[:, c - 1]), model_size), "model")
    majority = result["all_frames"]["majority_face"]
    said_same = {}
    sources = ("true_48x64", "true_24x32", "predicted_24x32", "true_24x32_blurred")
    for name, guess in zip(sources, (*labels_by_step[final], blurred_faces), strict=True):
        said_same[name] = {"same_as_last_context_face": accuracy(guess, last_face, sel),
                           "same_as_classified_last_context_24x32": accuracy(guess, last24, sel),
                           "majority_face": accuracy(guess, np.full_like(guess, majority), sel),
                           "correct": accuracy(guess, truth, sel)}
    result["tip_final_step_says_no_tip"] = {"step": final, "tip_episodes_in_contact": int(sel.sum()), **said_same}
    return result


# ----------------------------------------------------------------------------- 3. direction


def image_centroids(frames: torch.Tensor, background: torch.Tensor) -> np.ndarray:
    """(N, 3, h, w) -> (N, 2) pressure centroid as (x, y) = (column, -row) in pixels; NaN when none."""
    bg = background.permute(1, 2, 0).numpy()
    out = np.full((len(frames), 2), np.nan)
    for i, frame in enumerate(frames.permute(0, 2, 3, 1).numpy()):
        cen = pressure_centroid_px(frame, bg, floor_frac=FLOOR_FRAC)
        if cen is not None:
            out[i] = (cen[0], -cen[1])
    return out


def cosine(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cosine of (N, 2) vectors."""
    return (a * b).sum(1) / (np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1) + 1e-12)


def _summary(values: np.ndarray) -> dict:
    values = values[np.isfinite(values)]
    if not len(values):
        return {"n": 0}
    return {"n": int(len(values)), "mean": float(values.mean()), "median": float(np.median(values)),
            "q25": float(np.quantile(values, 0.25)), "q75": float(np.quantile(values, 0.75))}


def direction_study(eps: Episodes, roll: Rollout, truth24: torch.Tensor, last24: torch.Tensor,
                    background24: torch.Tensor, groups: dict[str, np.ndarray], steps: list[int], c: int) -> dict:
    """Imprint displacement (last context frame -> step k) predicted vs true: cosine and length ratio.

    Only episodes in contact at both frames whose true imprint moved at least
    MIN_DISPLACEMENT_PX count. Also the cosine between the true image displacement and the
    simulator's ``truth_centroid`` displacement (mm), which checks the image centroid.
    """
    start = image_centroids(last24, background24)
    out: dict = {}
    true_cache = {k: image_centroids(truth24[:, k - 1], background24) for k in steps}
    pred_cache = {k: image_centroids(roll.pred[:, k - 1], background24) for k in steps}
    for name, sel in groups.items():
        rows = {}
        for k in steps:
            frame = c - 1 + k
            d_true, d_pred = true_cache[k] - start, pred_cache[k] - start
            mm = eps.centroid_mm[:, frame] - eps.centroid_mm[:, c - 1]
            length = np.linalg.norm(d_true, axis=1)
            ok = sel & eps.contact[:, c - 1] & eps.contact[:, frame] & (length >= MIN_DISPLACEMENT_PX)
            ok &= np.isfinite(d_true).all(1) & np.isfinite(d_pred).all(1)
            cos = cosine(d_pred[ok], d_true[ok])
            ratio = np.linalg.norm(d_pred[ok], axis=1) / length[ok]
            mm_ok = np.isfinite(mm[ok]).all(1)
            rows[k] = {"n": int(ok.sum()), "cos": _summary(cos), "len_ratio": _summary(ratio),
                       "share_cos_over_0.7": float((cos > 0.7).mean()) if len(cos) else float("nan"),
                       "share_cos_below_0": float((cos < 0).mean()) if len(cos) else float("nan"),
                       "true_len_px": _summary(length[ok]),
                       "true_image_vs_truth_mm_cos": _summary(cosine(d_true[ok][mm_ok], mm[ok][mm_ok]))}
        out[name] = rows
    return out


# ----------------------------------------------------------------------------- 4. blur, motion, masks


LAPLACIAN = torch.tensor([[0.0, 1.0, 0.0], [1.0, -4.0, 1.0], [0.0, 1.0, 0.0]])


def laplacian_energy(frames: torch.Tensor) -> torch.Tensor:
    """(E, T, 3, h, w) -> (E, T) mean squared Laplacian (valid pixels): the images' fine detail."""
    e, t, ch, h, w = frames.shape
    kernel = LAPLACIAN.to(frames.dtype).expand(ch, 1, 3, 3)
    lap = F.conv2d(frames.reshape(e * t, ch, h, w), kernel, groups=ch)
    return (lap ** 2).mean(dim=(1, 2, 3)).view(e, t)


def imprint_region(frames: torch.Tensor, background: torch.Tensor) -> torch.Tensor:
    """(E, T, 3, h, w) -> (E, T, h, w) bool: pixels whose contact energy is >= FLOOR_FRAC of the frame's peak."""
    energy = ((frames - background) ** 2).sum(2)
    peak = energy.flatten(2).amax(2)
    return (energy >= FLOOR_FRAC * peak[..., None, None]) & (peak[..., None, None] > 0)


def region_mean(values: torch.Tensor, region: torch.Tensor) -> torch.Tensor:
    """(E, T, h, w) values averaged over the (E, T, h, w) region -> (T,)."""
    r = region.to(values.dtype)
    return (values * r).sum(dim=(0, 2, 3)) / r.sum(dim=(0, 2, 3)).clamp_min(1.0)


def noise_floor(eps: Episodes, size: tuple[int, int]) -> dict:
    """Laplacian energy of held-out true frames WITHOUT contact at the model's size: sensor noise
    plus the gel's fading imprint, the part of the truth's detail no deterministic model can predict."""
    free = eps.images[~eps.contact]
    if not len(free):
        return {"n": 0, "laplacian": float("nan")}
    return {"n": int(len(free)), "laplacian": float(laplacian_energy(area(to_float(free), size)[None]).mean())}


def resampling_control(last24: torch.Tensor, steps: int, shift_px: float = 0.5, seed: int = 0) -> torch.Tensor:
    """(E, 3, h, w) true last context frames, bilinearly re-sampled ``steps`` times, each time shifted by
    ``shift_px`` model pixels in a random direction (as the latent core warps its previous prediction
    with ``grid_sample``) -> (E, steps) Laplacian energy: the blur that re-warping alone makes."""
    e, _, h, w = last24.shape
    gen = torch.Generator().manual_seed(seed)
    grid = base_grid(h, w, last24.device, last24.dtype).expand(e, -1, -1, -1)
    frames, out = last24, []
    for _ in range(steps):
        angle = torch.rand(e, generator=gen) * 2 * math.pi
        offset = torch.stack([shift_px * angle.cos() * 2 / w, shift_px * angle.sin() * 2 / h], dim=1)
        frames = F.grid_sample(frames, grid + offset[:, None, None, :], mode="bilinear", padding_mode="border",
                               align_corners=False)
        out.append(laplacian_energy(frames[:, None])[:, 0])
    return torch.stack(out, dim=1)


def sharpness_and_motion(roll: Rollout, truth24: torch.Tensor, last24: torch.Tensor, background24: torch.Tensor,
                         groups: dict[str, np.ndarray]) -> dict:
    """Blur (Laplacian energy), predicted vs true change from the last frame, and the masks the model uses."""
    lap_pred, lap_true = laplacian_energy(roll.pred), laplacian_energy(truth24)
    lap_gen = laplacian_energy(roll.generated)
    lap_last = laplacian_energy(last24[:, None])[:, 0]
    lap_resampled = resampling_control(last24, roll.pred.shape[1])
    change_pred = per_sample_mse(roll.pred, last24[:, None].expand_as(roll.pred))
    change_true = per_sample_mse(truth24, last24[:, None].expand_as(truth24))
    err = per_sample_mse(roll.pred, truth24)
    region = imprint_region(truth24, background24[None, None])
    out: dict = {}
    for name, sel in groups.items():
        s = torch.from_numpy(sel)
        final_closer_to_last = (change_pred[s, -1] < err[s, -1]).float().mean()
        row = {
            "laplacian_pred": lap_pred[s].mean(0).tolist(), "laplacian_true": lap_true[s].mean(0).tolist(),
            "laplacian_generated": lap_gen[s].mean(0).tolist(), "laplacian_last_context": float(lap_last[s].mean()),
            "laplacian_ratio": (lap_pred[s].mean(0) / lap_true[s].mean(0)).tolist(),
            "laplacian_pred_over_last_context": (lap_pred[s].mean(0) / lap_last[s].mean()).tolist(),
            "laplacian_resampled_over_last_context": (lap_resampled[s].mean(0) / lap_last[s].mean()).tolist(),
            "change_pred": change_pred[s].mean(0).tolist(), "change_true": change_true[s].mean(0).tolist(),
            "change_ratio": (change_pred[s].mean(0) / change_true[s].mean(0)).tolist(),
            "final_pred_closer_to_last_context_than_to_truth": float(final_closer_to_last),
        }
        if torch.isfinite(roll.masks).all():
            names = ("moved_previous", "static_last_context", "generated")
            row["mask_in_imprint"] = {n: region_mean(roll.masks[s][:, :, j], region[s]).tolist()
                                      for j, n in enumerate(names)}
            row["mask_everywhere"] = {n: roll.masks[s][:, :, j].mean(dim=(0, 2, 3)).tolist()
                                      for j, n in enumerate(names)}
            row["flow_px_in_imprint"] = region_mean(roll.flow_px[s], region[s]).tolist()
        out[name] = row
    return out


# ----------------------------------------------------------------------------- report


def _fmt(v: float, digits: int = 3) -> str:
    return "nan" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.{digits}f}"


def print_report(r: dict) -> None:
    """The JSON report as readable tables."""
    p = print
    s = r["setup"]
    p(f"die model study: {s['model']} ({s['config']}, context {s['context']}, model size "
      f"{s['model_size'][0]}x{s['model_size'][1]}) on {s['data']}")
    p(f"  held-out: {s['episodes']} of {s['split']['val_episodes']} validation episodes (split val_fraction "
      f"{s['split']['val_fraction']}, seed {s['split']['seed']}, from checkpoint: {s['split']['from_checkpoint']}); "
      f"horizon {s['horizon']} steps (frames {s['context']}..{s['context'] + s['horizon'] - 1})")
    p(f"  tip episodes (face at last predicted frame != face at last context frame): {s['tip_episodes']}; "
      f"no tip: {s['no_tip_episodes']} (of which {s['rocked_back']} change face and roll back)")
    p(f"  background: {s['background']}")
    p("")
    p("1. per-step MSE at 24x32 (model / copy-last-context; ratio < 1 = better than copying)")
    err = r["errors"]
    header = "  step " + "".join(f"{g:>26}" for g in err)
    p(header)
    for k in range(len(err["all"]["model"])):
        cells = "".join(f"   {v['model'][k]*1e3:6.3f}/{v['copy_last'][k]*1e3:6.3f} ={v['ratio'][k]:5.2f}" for v in err.values())
        p(f"  {k + 1:4d}{cells}")
    p("  (MSE x 1e-3)")
    p("")
    f = r["faces"]
    a = f["all_frames"]
    p(f"2. nearest-neighbour face classifier (bank: {s['bank_frames']} contact frames of {s['bank_episodes']} "
      f"training episodes; canonical {CROP_PX}x{CROP_PX} px crop, high-passed, L2)")
    p(f"  held-out true contact frames (all frames of the episodes); majority face {a['majority_face']} "
      f"scores {_fmt(a['majority_acc'])}")
    p(f"  {'':14}{'all':>14}{'tip episodes':>16}{'faces != 20':>16}")
    for name in ("true_48x64", "true_24x32"):
        row = a[name]
        p(f"  {name:14}" + "".join(f"{_fmt(row[g]['acc']):>9} n={row[g]['n']:<5}"[:16].rjust(16)
                                   for g in ("all", "tip_episodes", "faces_not_20")))
    p("  at predicted steps (frames in true contact): accuracy all / tip episodes")
    p(f"  {'step':>6}{'true 48x64':>16}{'true 24x32':>16}{'pred 24x32':>16}{'no-tip guess':>16}")
    for k, row in f["per_step"].items():
        cells = "".join(f"{_fmt(row[n]['all']['acc'], 2):>8} / {_fmt(row[n]['tip_episodes']['acc'], 2):<5}"
                        for n in ("true_48x64", "true_24x32", "predicted_24x32", "no_tip_guess"))
        p(f"  {k:>6}{cells}   (n={row['true_48x64']['all']['n']}/{row['true_48x64']['tip_episodes']['n']})")
    b = f["blur_control"]
    p(f"  blur control at step {b['step']}: true 24x32 frames blurred (Gaussian sigma {b['sigma_px_at_24x32']} px) "
      f"to the predictions' Laplacian energy: accuracy {_fmt(b['all']['acc'], 2)} / tip {_fmt(b['tip_episodes']['acc'], 2)}")
    t = f["tip_final_step_says_no_tip"]
    p(f"  tip episodes at step {t['step']} ({t['tip_episodes_in_contact']} in contact): share classified as")
    p(f"    {'':20}{'right face':>11}{'last ctx face':>14}{'own label of last ctx':>23}{'face ' + str(a['majority_face']):>9}")
    for name in ("true_48x64", "true_24x32", "predicted_24x32", "true_24x32_blurred"):
        v = t[name]
        p(f"    {name:20}{_fmt(v['correct']['acc']):>11}{_fmt(v['same_as_last_context_face']['acc']):>14}"
          f"{_fmt(v['same_as_classified_last_context_24x32']['acc']):>23}{_fmt(v['majority_face']['acc']):>9}")
    p("")
    p("3. imprint displacement, last context frame -> step k (24x32 centroid of the difference to the background)")
    for group, rows in r["direction"].items():
        p(f"  {group}:")
        p(f"  {'step':>6}{'n':>5}{'cos med':>9}{'cos mean':>9}{'cos>0.7':>9}{'cos<0':>7}{'|pred|/|true| med':>19}"
          f"{'|true| px med':>15}{'img vs truth_mm cos':>21}")
        for k, v in rows.items():
            if not v["n"]:
                p(f"  {k:>6}{0:>5}")
                continue
            p(f"  {k:>6}{v['n']:>5}{_fmt(v['cos']['median'], 2):>9}{_fmt(v['cos']['mean'], 2):>9}"
              f"{_fmt(v['share_cos_over_0.7'], 2):>9}{_fmt(v['share_cos_below_0'], 2):>7}"
              f"{_fmt(v['len_ratio']['median'], 2):>19}{_fmt(v['true_len_px']['median'], 2):>15}"
              f"{_fmt(v['true_image_vs_truth_mm_cos']['median'], 2):>21}")
    p("")
    p("4. blur and motion per step (Laplacian energy x1e-3; change = MSE to the last context frame x1e-3)")
    nf = r["noise_floor"]
    p(f"  noise floor: Laplacian of {nf['n']} held-out frames without contact {_fmt(nf['laplacian'] * 1e3)}")
    p("  p/ctx: predicted Laplacian / the last context frame's; rs/ctx: the same for the last context frame only")
    p("  re-sampled bilinearly once per step by a 0.5 px shift (no model): the blur that re-warping alone makes")
    for group, v in r["sharpness"].items():
        p(f"  {group}: final prediction closer to the last context frame than to the truth in "
          f"{_fmt(v['final_pred_closer_to_last_context_than_to_truth'], 2)} of episodes; "
          f"last context frame's Laplacian {v['laplacian_last_context']*1e3:.3f}")
        has_masks = "mask_in_imprint" in v
        extra = f"{'mask in imprint: moved/static/gen':>34}{'flow px':>8}" if has_masks else ""
        p(f"  {'step':>6}{'lap pred':>9}{'lap true':>9}{'ratio':>7}{'p/ctx':>7}{'rs/ctx':>7}{'lap gen':>9}"
          f"{'chg pred':>9}{'chg true':>9}{'ratio':>7}{extra}")
        for k in range(len(v["laplacian_pred"])):
            line = (f"  {k + 1:>6}{v['laplacian_pred'][k]*1e3:9.3f}{v['laplacian_true'][k]*1e3:9.3f}"
                    f"{v['laplacian_ratio'][k]:7.2f}{v['laplacian_pred_over_last_context'][k]:7.2f}"
                    f"{v['laplacian_resampled_over_last_context'][k]:7.2f}{v['laplacian_generated'][k]*1e3:9.3f}"
                    f"{v['change_pred'][k]*1e3:9.3f}{v['change_true'][k]*1e3:9.3f}{v['change_ratio'][k]:7.2f}")
            if has_masks:
                m = v["mask_in_imprint"]
                line += (f"{m['moved_previous'][k]:>18.2f} /{m['static_last_context'][k]:5.2f} /{m['generated'][k]:5.2f}"
                         f"{v['flow_px_in_imprint'][k]:8.2f}")
            p(line)
    p("")
    p(f"wall time {r['wall_s']:.1f} s")


# ----------------------------------------------------------------------------- main


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--episodes", type=int, default=300, help="held-out episodes to study (default 300)")
    ap.add_argument("--model", type=Path, default=DEFAULT_MODEL, help="checkpoint, run dir or bundled name")
    ap.add_argument("--data", type=Path, default=DEFAULT_DATA, help="the die dataset the model was trained on")
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT, help="JSON report (default /tmp/die_model_study.json)")
    ap.add_argument("--bank-episodes", type=int, default=None,
                    help="training episodes in the classifier's bank (default: all of the training split)")
    ap.add_argument("--steps", default="1,3,6,9,12,15", help="predicted steps for the face and direction tables")
    ap.add_argument("--horizon", type=int, default=None, help="steps to predict (default: the training horizon)")
    return ap.parse_args(argv)


def main(argv: list[str] | None = None) -> dict:
    args = parse_args(argv)
    torch.set_num_threads(1)
    t0 = time.perf_counter()
    model_path = resolve_model(str(args.model))
    model = load_predictor(model_path)
    store = EpisodeStore(args.data)
    train, val, split_info = held_out_split(model_path, store)
    c, size = model.context_frames, model.model_size
    frames = store.meta.num_actions + 1
    horizon = args.horizon or min(15, frames - c)  # the die's training window: 3 + 15 frames
    if c + horizon > frames:
        raise SystemExit(f"context {c} + horizon {horizon} frames do not fit episodes of {frames} frames")
    steps = sorted({int(k) for k in args.steps.split(",") if 1 <= int(k) <= horizon} | {horizon})

    eps = load_episodes(store, val[: args.episodes])
    last_face, final_face = eps.face[:, c - 1], eps.face[:, c - 1 + horizon]
    tip = final_face != last_face
    rocked = ~tip & (eps.face[:, c - 1:c + horizon] != last_face[:, None]).any(1)
    groups = {"all": np.ones_like(tip), "tip": tip, "no_tip": ~tip}

    background, bg_source = estimate_background(store, train)
    background24 = area(background[None], size)[0]
    roll = predict(model, eps, horizon)
    truth24 = area(to_float(eps.images[:, c:c + horizon]).flatten(0, 1), size).view(len(eps.index), horizon, 3, *size)
    last24 = area(to_float(eps.images[:, c - 1]), size)

    clf = build_classifier(store, train, background, size, args.bank_episodes)
    report = {
        "setup": {"model": str(model_path), "data": str(args.data), "config": model.config.name, "context": c,
                  "model_size": list(size), "horizon": horizon, "episodes": int(len(eps.index)),
                  "split": split_info, "tip_episodes": int(tip.sum()), "no_tip_episodes": int((~tip).sum()),
                  "rocked_back": int(rocked.sum()), "background": bg_source,
                  "bank_frames": int(len(clf.labels)),
                  "bank_episodes": len(train) if args.bank_episodes is None else min(args.bank_episodes, len(train)),
                  "classifier": f"1-NN, L2 on unit-length high-passed {CROP_PX}x{CROP_PX} crops centred on the "
                                "imprint and rotated by its 3rd moment, after subtracting the no-contact background",
                  "held_out_episode_indices": eps.index.tolist()},
        "errors": error_table(roll.pred, truth24, last24, groups),
        "faces": face_study(clf, eps, roll, tip, steps, size, c),
        "direction": direction_study(eps, roll, truth24, last24, background24, groups, steps, c),
        "sharpness": sharpness_and_motion(roll, truth24, last24, background24, groups),
        "noise_floor": noise_floor(eps, size),
    }
    report["wall_s"] = time.perf_counter() - t0
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=1, default=float))
    print_report(report)
    print(f"report written to {args.out}")
    return report


if __name__ == "__main__":
    main(sys.argv[1:])
