"""PNG plots for artoo-eval (matplotlib, Agg backend).

Each function takes the ``results`` dict of :func:`exporter.eval.runner.collect` and writes
one figure; :func:`make_all` returns ``[(title, path relative to out/..)]``.
File names start with the experiment key (``e1_``, ``e4_``, ...), which the
report uses to put each figure under its table.
"""
from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from .registry import ALL_SYSTEMS  # noqa: E402

SNR_COLS = ["mixed_-10", "mixed_-5", "mixed_0", "mixed_5", "mixed_10", "clean"]
SNR_X = [-10, -5, 0, 5, 10, 15]          # clean drawn at 15
STYLE = {
    "artoo_tts_mel": ("C0", "--", "o"), "artoo_tts_wav": ("C0", "-", "o"), "artoo_ps_wav": ("C0", ":", "s"),
    "artoo_untrained": ("C7", "-", "P"), "ps_detached": ("C8", "-", "^"),
    "ggwave_normal": ("C3", "-", "D"), "ggwave_fast": ("C1", "-", "D"), "ggwave_fastest": ("C5", "-", "D"),
    "whisper_tiny": ("C2", "-", "v"),
    "artoo_tts_wav_rx": ("C9", "-", "*"), "artoo_fast_rx": ("C4", "-", "*"), "artoo_robust_rx": ("C6", "-", "*"),
}



def _finish(fig, ax, path: Path, title: str, ylabel: str | None = None, which: str = "major",
            grid_axis: str = "both", legend: dict | None = None) -> bool:
    """The end every plot shares: y label, grid, legend, title, then save."""
    if ylabel is not None:
        ax.set_ylabel(ylabel)
    ax.grid(axis=grid_axis, alpha=0.3, which=which)
    if legend is not None:
        ax.legend(**legend)
    ax.set_title(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return True


def _label(key: str) -> str:
    return ALL_SYSTEMS.get(key, (key,))[0]


def _val(cells: dict, col: str, metric: str):
    c = cells.get(col)
    if not c or not c.get("n") or c.get(metric) is None:
        return None
    return float(c[metric])


def _line(ax, key, xs, ys):
    pts = [(x, y) for x, y in zip(xs, ys) if y is not None]
    if not pts:
        return
    color, ls, mk = STYLE.get(key, ("k", "-", "."))
    ax.plot([p[0] for p in pts], [p[1] for p in pts], color=color, ls=ls, marker=mk, ms=4, lw=1.4, label=_label(key))


def cer_vs_snr(results: dict, path: Path) -> bool:
    e1 = results.get("e1")
    if not e1:
        return False
    fig, ax = plt.subplots(figsize=(7, 4.2))
    for key, cells in e1.items():
        _line(ax, key, SNR_X, [_val(cells, c, "cer") for c in SNR_COLS])
    ax.set_xticks(SNR_X, ["-10", "-5", "0", "5", "10", "clean"])
    ax.set_xlabel("SNR (dB), mixed noise")
    ax.set_ylim(bottom=0)
    return _finish(fig, ax, path, "Experiment 1: CER vs SNR", "CER (%)", legend=dict(fontsize=7, loc="upper right"))


def channel_bars(results: dict, path: Path) -> bool:
    e6 = results.get("e6")
    if not e6:
        return False
    import numpy as np

    rows = []
    for key in ("artoo_tts_wav", "artoo_ps_wav"):
        rows += [c for c in e6.get(key, {}) if c not in rows]
    if not rows:
        return False
    fig, ax = plt.subplots(figsize=(max(7, 0.8 * len(rows) + 2), 4.2))
    x = np.arange(len(rows))
    for j, (key, color) in enumerate((("artoo_tts_wav", "C0"), ("artoo_ps_wav", "C1"))):
        ys = [_val(e6.get(key, {}), r, "cer") for r in rows]
        ax.bar(x + (j - 0.5) * 0.38, [y if y is not None else 0 for y in ys], 0.38, color=color,
               label="TTS_WAV (co-trained)" if j == 0 else "PS_WAV (procedural)")
    ax.set_xticks(x, [r.replace("rir:rir_", "room: ").replace("_", " ") for r in rows], rotation=35, ha="right", fontsize=7)
    return _finish(fig, ax, path, "Experiment 6: channel effects", "CER (%)", grid_axis="y", legend=dict(fontsize=8))


def cer_vs_length(results: dict, path: Path) -> bool:
    e4 = results.get("e4")
    if not e4:
        return False
    fig, ax = plt.subplots(figsize=(7, 4.2))
    for key, cells in e4.items():
        lens = sorted(int(k) for k in cells)
        _line(ax, key, lens, [_val(cells, str(n), "cer") for n in lens])
    ax.set_xscale("log")
    ax.set_xlabel("message length (characters)")
    ax.set_ylim(bottom=0)
    return _finish(fig, ax, path, "Experiment 4: CER vs message length", "CER (%), 5 dB", which="both",
                   legend=dict(fontsize=7))


def rate_vs_robustness(results: dict, path: Path) -> bool:
    e1 = results.get("e1")
    if not e1:
        return False
    fig, ax = plt.subplots(figsize=(7, 4.5))
    any_pt = False
    for idx, (key, cells) in enumerate(e1.items()):
        rates = [c["chars_per_s"] for c in cells.values() if c.get("n") and c.get("chars_per_s")]
        if not rates:
            continue
        rate = rates[0]
        em0, em5 = _val(cells, "mixed_0", "em"), _val(cells, "mixed_5", "em")
        color, _, mk = STYLE.get(key, ("k", "-", "."))
        pts = [(y, f) for y, f in ((em0, "none"), (em5, color)) if y is not None]
        for y, face in pts:
            ax.scatter([rate], [y], marker=mk, s=45, edgecolors=color, facecolors=face)
            any_pt = True
        if len(pts) == 2:
            ax.plot([rate, rate], [em0, em5], color=color, lw=0.8)
        if pts:
            ax.annotate(_label(key), (rate, max(p[0] for p in pts)), fontsize=6, xytext=(4, 3 + 7 * (idx % 3)),
                        textcoords="offset points")
    if not any_pt:
        plt.close(fig)
        return False
    ax.set_xscale("log")
    from matplotlib.ticker import ScalarFormatter

    for axis in (ax.xaxis,):
        axis.set_major_formatter(ScalarFormatter())
        axis.set_minor_formatter(ScalarFormatter())
    ax.tick_params(axis="x", which="minor", labelsize=6)
    ax.set_xlabel("character rate (characters per second of audio)")
    ax.set_ylim(-3, 112)
    return _finish(fig, ax, path, "Experiment 8: rate against robustness",
                   "exact match (%)  (hollow: 0 dB, filled: 5 dB)", which="both")


def make_all(results: dict, out: Path, meta: dict | None = None) -> list[tuple[str, str]]:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    made = []
    for name, title, fn in (("e1_cer_vs_snr.png", "CER vs SNR", cer_vs_snr),
                            ("e4_cer_vs_length.png", "CER vs message length", cer_vs_length),
                            ("e6_channel_effects.png", "Channel effects", channel_bars),
                            ("e8_rate_vs_robustness.png", "Rate vs robustness", rate_vs_robustness)):
        try:
            if fn(results, out / name):
                made.append((title, f"{out.name}/{name}"))
        except Exception as e:  # a plot must not lose the run's results
            import sys

            print(f"[artoo-eval] plot {name} failed: {type(e).__name__}: {e}", file=sys.stderr)
    return made
