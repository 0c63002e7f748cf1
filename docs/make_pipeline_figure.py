"""Draw docs/figures/pipeline.png, the picture of one epoch of velm used in the README."""

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
from matplotlib.patches import FancyArrowPatch, FancyBboxPatch

BOXES = {
    "real": (0.02, 0.62, "real environment\n(unknown dynamics)"),
    "model": (0.27, 0.62, "model learning\nf by symbolic regression\nε with confidence 1−β"),
    "sac": (0.52, 0.62, "policy training\nSAC on the learned\nmodel F = f + [−ε, ε]"),
    "distil": (0.77, 0.62, "distil π_NN into\nK_t s + b_t, verify by\nTaylor-model reach"),
    "shield": (0.37, 0.08, "shield: play π_NN only while\nF(s, a_NN) stays in the verified\ninductive boxes, else K_t s + b_t"),
}
W, H = 0.19, 0.26


def main() -> None:
    fig, ax = plt.subplots(figsize=(11, 4.2), dpi=110)
    ax.set_axis_off()
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    colours = {"real": "#f4d6a0", "model": "#b9d7ea", "sac": "#c9e4c5", "distil": "#e2c6e8", "shield": "#f6b5a8"}
    centres = {}
    for key, (x, y, text) in BOXES.items():
        w = W * (1.25 if key == "shield" else 1.0)
        ax.add_patch(FancyBboxPatch((x, y), w, H, boxstyle="round,pad=0.01", fc=colours[key], ec="#333333"))
        ax.text(x + w / 2, y + H / 2, text, ha="center", va="center", fontsize=9.5)
        centres[key] = (x, y, w)

    def arrow(a, b, label, start, end, rad=0.0):
        ax.add_patch(FancyArrowPatch(start, end, arrowstyle="-|>", mutation_scale=14, lw=1.3, color="#333333",
                                     connectionstyle=f"arc3,rad={rad}"))
        mx, my = (start[0] + end[0]) / 2, (start[1] + end[1]) / 2
        dy = 0.17 if abs(start[1] - end[1]) < 1e-9 else 0.035
        ax.text(mx, my + dy, label, ha="center", fontsize=8.5, style="italic")

    arrow("real", "model", "transitions", (0.21, 0.75), (0.27, 0.75))
    arrow("model", "sac", "f, ε", (0.46, 0.75), (0.52, 0.75))
    arrow("sac", "distil", "π_NN", (0.71, 0.75), (0.77, 0.75))
    arrow("distil", "shield", "verified π_θ + boxes", (0.86, 0.62), (0.61, 0.27), rad=-0.2)
    arrow("shield", "real", "shielded actions", (0.37, 0.20), (0.11, 0.62), rad=-0.2)
    ax.set_title("one epoch of velm (Algorithm 1 of the paper)", fontsize=11)
    out = Path(__file__).parent / "figures" / "pipeline.png"
    fig.savefig(out, bbox_inches="tight")
    print(out)


if __name__ == "__main__":
    main()
