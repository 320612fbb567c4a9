"""The training curves of a run: loss, val mAP and val segm AP50 per category, per epoch."""

from __future__ import annotations

from pathlib import Path

from funcbin.io import atomic_write


def plot_curves(history: list[dict], path: Path) -> None:
    """PNG of training loss, val mAP and val segm AP50 per category, per epoch."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ep = [h["epoch"] for h in history]
    fig, (a, b, c) = plt.subplots(1, 3, figsize=(15, 4))
    a.plot(ep, [h["train"]["loss"] for h in history], "o-", label="total")
    for k in sorted(history[-1]["train"]["losses"]):
        a.plot(ep, [h["train"]["losses"].get(k, float("nan")) for h in history], ".--", label=k)
    a.set_xlabel("epoch")
    a.set_ylabel("train loss")
    a.set_yscale("log")
    a.legend(fontsize=7)
    ev = [h for h in history if h.get("val")]
    for iou in ("segm", "bbox"):
        for key, style in (("AP", "o-"), ("AP50", "s--")):
            b.plot([h["epoch"] for h in ev], [h["val"][iou][key] or 0.0 for h in ev], style, label=f"{iou} {key}")
    b.set_xlabel("epoch")
    b.set_ylabel("val mAP")
    b.set_ylim(0, 1)
    b.legend(fontsize=7)
    b.grid(alpha=0.3)
    cats = sorted(ev[-1]["val"]["segm"].get("per_category", {})) if ev else []
    for name in cats:
        c.plot([h["epoch"] for h in ev],
               [(h["val"]["segm"].get("per_category", {}).get(name, {}).get("AP50") or 0.0) for h in ev],
               "o-", label=name)
    c.set_xlabel("epoch")
    c.set_ylabel("val segm AP50 per category")
    c.set_ylim(0, 1)
    if cats:
        c.legend(fontsize=7)
    c.grid(alpha=0.3)
    fig.tight_layout()
    atomic_write(path, lambda p: fig.savefig(p, dpi=100))
    plt.close(fig)
