"""CoCoNet on held-out samples: pose errors before / after one refinement pass, contact scores.

Works on prepared samples (`cari4d.coconet.data.build_samples`), whose targets are the deltas from
the perturbed initial poses to the (symmetry-resolved) ground truth, so the error before
refinement is the size of the target and the error after is the size of target - prediction.
"""

from __future__ import annotations

import numpy as np


def _angle_deg(R: np.ndarray) -> np.ndarray:
    cos = (np.trace(R, axis1=-2, axis2=-1) - 1) / 2
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def evaluate_samples(model, data: dict[str, np.ndarray], half_diameter: float = 0.85,
                     threshold: float = 0.5, batch: int = 4) -> dict[str, float]:
    """Mean errors before / after and contact accuracy / precision / recall / F1.

    ``half_diameter`` (m) converts the translation targets back to metres (they are stored in units of
    half the body diameter; ~0.85 m for the synthetic adults).
    """
    import torch

    from cari4d.coconet.model import rot6d_to_matrix
    from cari4d.eval.metrics import binary_scores

    preds: dict[str, list] = {}
    model.eval()
    with torch.no_grad():
        for i in range(0, len(data["observed"]), batch):
            obs = torch.from_numpy(data["observed"][i:i + batch].astype(np.float32))
            ren = torch.from_numpy(data["rendered"][i:i + batch].astype(np.float32))
            for k, v in model(obs, ren).items():
                preds.setdefault(k, []).append(v.double().numpy())
    p = {k: np.concatenate(v) for k, v in preds.items()}
    R_t = rot6d_to_matrix(torch.from_numpy(data["obj_rot6d"]).double()).numpy()
    R_p = rot6d_to_matrix(torch.from_numpy(p["obj_rot6d"])).numpy()
    B_t = rot6d_to_matrix(torch.from_numpy(data["body_rot6d"]).double()).numpy()
    B_p = rot6d_to_matrix(torch.from_numpy(p["body_rot6d"])).numpy()
    cm = 100 * half_diameter
    out = {
        "obj_rot_deg_before": float(_angle_deg(R_t).mean()),
        "obj_rot_deg_after": float(_angle_deg(np.swapaxes(R_p, -1, -2) @ R_t).mean()),
        "obj_transl_cm_before": float(np.linalg.norm(data["obj_transl"], axis=-1).mean() * cm),
        "obj_transl_cm_after": float(np.linalg.norm(data["obj_transl"] - p["obj_transl"], axis=-1).mean() * cm),
        "body_transl_cm_before": float(np.linalg.norm(data["body_transl"], axis=-1).mean() * cm),
        "body_transl_cm_after": float(np.linalg.norm(data["body_transl"] - p["body_transl"], axis=-1).mean() * cm),
        "body_bone_deg_before": float(_angle_deg(B_t).mean()),
        "body_bone_deg_after": float(_angle_deg(np.swapaxes(B_p, -1, -2) @ B_t).mean()),
    }
    prob = 1 / (1 + np.exp(-p["contact_logits"]))
    scores = binary_scores(prob > threshold, data["contacts"] > 0.5)
    out.update({f"contact_{k}": v for k, v in scores.items()})
    out["contact_positive_rate"] = float((data["contacts"] > 0.5).mean())
    out["windows"] = int(len(data["observed"]))
    out["calibration"] = reliability_bins(prob.ravel(), data["contacts"].ravel() > 0.5)
    return out


def reliability_bins(prob: np.ndarray, label: np.ndarray, bins: int = 10) -> list[dict]:
    """Predicted probability vs observed frequency per bin (for the reliability plot)."""
    edges = np.linspace(0, 1, bins + 1)
    rows = []
    for lo, hi in zip(edges[:-1], edges[1:]):
        sel = (prob >= lo) & ((prob < hi) | (hi == 1.0))
        if sel.any():
            rows.append({"bin": [float(lo), float(hi)], "count": int(sel.sum()),
                         "mean_prob": float(prob[sel].mean()), "frequency": float(label[sel].mean())})
    return rows


def plot_reliability(rows: list[dict], path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(4, 4))
    ax.plot([0, 1], [0, 1], "k--", lw=1, label="perfectly calibrated")
    ax.plot([r["mean_prob"] for r in rows], [r["frequency"] for r in rows], "o-", label="CoCoNet")
    for r in rows:
        ax.annotate(str(r["count"]), (r["mean_prob"], r["frequency"]), fontsize=7, xytext=(3, -8),
                    textcoords="offset points")
    ax.set_xlabel("predicted contact probability")
    ax.set_ylabel("observed contact frequency")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    ax.legend(loc="upper left", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_curve(curve: dict, path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.5))
    train = np.asarray(curve["train"])
    k = max(1, len(train) // 50)
    smooth = np.convolve(train, np.ones(k) / k, mode="valid")
    ax.plot(np.arange(len(smooth)) + k, smooth, label=f"train (mean of {k} steps)")
    if curve.get("val"):
        ax.plot(curve["val_step"], curve["val"], "o-", label="validation")
    ax.set_xlabel("step")
    ax.set_ylabel("weighted loss")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
