"""Artoo against GGWave on the same streams: does Artoo deliver wherever
GGWave delivers, and where does it deliver when GGWave does not?

    python benchmarks/bench_vs_ggwave.py [--n 100] [--seed 0] [--conditions LIST]
        [--profiles normal,robust] [--protocols normal,fast,fastest] [--json FILE] [--plot PNG]
    python benchmarks/bench_vs_ggwave.py --load A.json B.json --plot docs/plots/vs_ggwave.png

Every system gets the same messages (benchmarks/streams.py: half held-out
corpus messages, half uniformly random payloads), strung into one stream per
condition with the same gaps and the same channel (noise, rooms, drift,
reverb, seeded per condition), and is decoded the way a robot would listen:
Artoo by the real streaming Receiver, GGWave (PyPI ggwave, its audible
protocols, exporter/baselines/ggwave_link.py) by one decoder instance fed the
whole stream. Exact match, scored by streams.score (text and time); anything
else a system reports as valid counts as wrong valid (GGWave has no check
over its payload, so everything it outputs is "valid").

GGWave sends one byte per symbol, a robot command as the placeholder "#"
(benchmarks/rates.py): its payload is never longer than Artoo's, and two
commands are never told apart, which can only flatter it. Rates count all air
time (Artoo: lead, chirp, header, parity, tail and the gaps between segments;
GGWave: its whole waveform) over these messages, so long random payloads
weigh in; benchmarks/rates.py has the 8-16-symbol rates.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Any, Sequence

REPO = Path(__file__).resolve().parents[1]
if not __package__ and str(REPO) not in sys.path:  # run as a script (python benchmarks/x.py)
    sys.path.insert(0, str(REPO))

from benchmarks import rates as R  # noqa: E402
from benchmarks import streams as S  # noqa: E402
from edge_runtime import profiles  # noqa: E402
from edge_runtime.config import AUDIO, FRAME  # noqa: E402
from edge_runtime.seqstate import SeqStore  # noqa: E402

DEFAULT_CONDITIONS = ("clean,mixed_-5dB,mixed_-10dB,drift+2%,drift-2%,reverb_rt60_2.5s,"
                      "simroom_1m_real_10dB,simroom_3m_real_5dB,room_real_10dB")


class GGWaveSynth:
    """streams.Synth's interface for one GGWave protocol: (audio, samples to
    its end). No lead silence: its start marker is where it starts."""

    frame = replace(FRAME, lead_s=0.0)   # streams.build_stream places chirps lead_s in

    def __init__(self, link: Any) -> None:
        self.link = link
        self._cache: dict[tuple[int, ...], Any] = {}

    def __call__(self, ids: Sequence[int]) -> tuple[Any, int]:
        key = tuple(ids)
        if key not in self._cache:
            self._cache[key] = self.link.transmit(R.ggwave_text(list(key)))
        wav = self._cache[key]
        return wav, len(wav)


def ggwave_condition(link: Any, payloads: list[list[int]], cond: S.Condition, seed: int) -> dict:
    """One condition's stream through one GGWave protocol, scored like Artoo's."""
    synth = GGWaveSynth(link)
    stream = S.build_stream(synth, payloads, cond, seed)
    for s, ids in zip(stream.sent, payloads):    # score against what GGWave was given
        s.text = R.ggwave_text(ids)
    t0 = time.perf_counter()
    got = [S.Received(text, True, t, t, t, 1.0) for t, text in link.receive_stream(stream.wav)]
    wall = time.perf_counter() - t0
    sc = S.score(stream.sent, got)
    res = dict(condition=cond.name, describe=cond.describe(), stream_s=stream.seconds,
               rx_wall_s=wall, **sc.to_dict())
    if cond.room:
        res["per_room_em"] = S.per_room_em(stream.sent, sc)
    return res


def run(n: int, seed: int, conditions: list[str], artoo_profiles: list[str], protocols: list[str],
        models_dir: str | None = None, log: Any = None) -> dict:
    from edge_runtime import Transmitter
    from exporter.baselines.ggwave_link import GGWaveLink, ggwave_available

    payloads = S.test_payloads(n, seed)
    n_sym = sum(map(len, payloads))
    conds = S.resolve_conditions(conditions)
    systems: list[dict] = []

    def system(label: str, secs: float, run_one: Any) -> None:
        """Every condition through ``run_one(cond)``, logged, as one system."""
        rows = []
        for cond in conds:
            t0 = time.perf_counter()
            rows.append(run_one(cond))
            if log:
                log(f"  {label} {cond.name}: EM {rows[-1]['em_rate']:.1%}, "
                    f"wrong valid {rows[-1]['wrong_valid']}, {time.perf_counter() - t0:.0f} s")
        systems.append(dict(system=label, air_s=secs, symbols_per_s=n_sym / secs, rows=rows))

    bundle = S.load_bundle(models_dir) if artoo_profiles else None
    for name in artoo_profiles:
        tx = Transmitter(bundle=bundle, profile=name, seq_store=SeqStore(persist=False, start=0))
        synth = S.Synth(tx)
        system(f"artoo-{name}", sum(R.artoo_seconds(tx, p) for p in payloads),
               lambda cond, synth=synth: S.run_condition(bundle, synth, payloads, cond, seed))
    if protocols and not ggwave_available():
        raise SystemExit("bench_vs_ggwave: ggwave is not installed (pip install ggwave scipy)")
    for proto in protocols:
        link = GGWaveLink(proto)
        system(f"ggwave-{proto}", sum(len(link.transmit(R.ggwave_text(p))) for p in payloads) / AUDIO.sample_rate,
               lambda cond, link=link: ggwave_condition(link, payloads, cond, seed))
    return dict(n=n, seed=seed, symbols=n_sym, conditions=[c.name for c in conds],
                describe={c.name: c.describe() for c in conds}, systems=systems)


def pooled(rows: dict[str, dict], conditions: Sequence[str]) -> tuple[float, int]:
    """(exact-match rate, wrong valid) of several rows of one system taken
    as one (e.g. every recording of real_<snr>dB)."""
    rs = [rows[c] for c in conditions]
    return sum(r["em"] for r in rs) / sum(r["n"] for r in rs), sum(r["wrong_valid"] for r in rs)


def format_report(res: dict) -> str:
    systems = res["systems"]
    names = [s["system"] for s in systems]
    w = max(12, *(len(n) for n in names))
    lines = [f"Artoo and GGWave on the same streams: {res['n']} messages per row (half uniformly random "
             f"payloads), seed {res['seed']}; exact-match delivery, wrong valid in brackets",
             f"{'condition':<28}" + "".join(f"{n:>{w + 2}}" for n in names)]
    by = {s["system"]: {r["condition"]: r for r in s["rows"]} for s in systems}

    def cell(em: float, wrong: int) -> str:
        return f"{100 * em:>{w - 4}.0f}% ({wrong:>2})"

    for c in res["conditions"]:
        cells = [by[n][c] for n in names]
        lines.append(f"{c:<28}" + "".join(cell(r["em_rate"], r["wrong_valid"]) for r in cells))
        if all("per_room_em" in r for r in cells):
            for room in cells[0]["per_room_em"]:
                lines.append(f"  {room[:26]:<26}" + "".join(f"{100 * r['per_room_em'][room]:>{w - 4}.0f}%     "
                                                           for r in cells))
    real = [c for c in res["conditions"] if c.startswith("real_")]
    if len(real) > 1:   # every recording of real_<snr>dB, pooled
        lines.append(f"{'all ' + str(len(real)) + ' recordings':<28}"
                     + "".join(cell(*pooled(by[n], real)) for n in names))
    lines.append(f"{'symbols/s, all air time':<28}" + "".join(f"{s['symbols_per_s']:>{w + 2}.2f}" for s in systems))
    art = [n for n in names if n.startswith("artoo")]
    gg = [n for n in names if n.startswith("ggwave")]
    if art and gg:
        lines.append("")
        for a in art:
            behind = [f"{c} ({100 * by[a][c]['em_rate']:.0f} vs {max(100 * by[g][c]['em_rate'] for g in gg):.0f})"
                      for c in res["conditions"] if by[a][c]["em_rate"] < max(by[g][c]["em_rate"] for g in gg)]
            # a room row can win overall and still lose in one room
            for c in res["conditions"]:
                rooms = by[a][c].get("per_room_em") or {}
                for room, em in rooms.items():
                    best = max(by[g][c].get("per_room_em", {}).get(room, 0.0) for g in gg)
                    if em < best:
                        behind.append(f"{c}:{Path(room).stem} ({100 * em:.0f} vs {100 * best:.0f})")
            lines.append(f"{a} delivers less than the best GGWave protocol on: " + (", ".join(behind) or "none"))
    wrong = {n: sum(r["wrong_valid"] for r in by[n].values()) for n in names}
    lines.append("wrong valid over all rows: " + ", ".join(f"{n} {v}" for n, v in wrong.items()))
    return "\n".join(lines)


def merge(parts: list[dict]) -> dict:
    """Several runs of the same systems (e.g. the default rows, then
    real_0dB) as one result, rows in order; a condition run twice keeps its
    last run."""
    out = dict(parts[0], conditions=[], describe={}, systems=[])
    by: dict[str, dict] = {}
    for res in parts:
        out["describe"].update(res["describe"])
        for c in res["conditions"]:
            if c not in out["conditions"]:
                out["conditions"].append(c)
        for s in res["systems"]:
            d = by.setdefault(s["system"], dict(s, rows={}))
            d["rows"].update({r["condition"]: r for r in s["rows"]})
    for d in by.values():
        out["systems"].append(dict(d, rows=[d["rows"][c] for c in out["conditions"] if c in d["rows"]]))
    return out


def plot(res: dict, path: Path) -> None:
    """Grouped bars: exact-match delivery per row and system, the number of
    messages wrongly reported valid above each bar that has any; the
    recordings of real_<snr>dB pooled into one group."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    systems = res["systems"]
    real = [c for c in res["conditions"] if c.startswith("real_")]
    groups = [c for c in res["conditions"] if c not in real] + (["real noise, pooled"] if real else [])

    def cell(s: dict, g: str) -> tuple[float, int]:
        rate, wrong = pooled({r["condition"]: r for r in s["rows"]}, real if g == "real noise, pooled" else [g])
        return 100 * rate, wrong

    fig, ax = plt.subplots(figsize=(max(8.0, 1.1 * len(groups) + 2), 4.2))
    width = 0.8 / len(systems)
    x = np.arange(len(groups))
    seen = {True: 0, False: 0}      # shade within each family: Artoo blues, GGWave oranges
    for k, s in enumerate(systems):
        vals = [cell(s, g) for g in groups]
        artoo = s["system"].startswith("artoo")
        shade = 0.45 + 0.2 * seen[artoo]
        seen[artoo] += 1
        bars = ax.bar(x + (k - (len(systems) - 1) / 2) * width, [v for v, _ in vals], width,
                      label=f"{s['system']} ({s['symbols_per_s']:.1f} sym/s)",
                      color=plt.get_cmap("Blues" if artoo else "Oranges")(shade),
                      edgecolor="black" if artoo else "none", linewidth=0.5)
        for b, (_, wrong) in zip(bars, vals):
            if wrong:
                ax.annotate(f"{wrong}✗", (b.get_x() + b.get_width() / 2, b.get_height()),
                            ha="center", va="bottom", fontsize=6, color="tab:red")
    ax.set_xticks(x, [g.replace("_", " ") for g in groups], rotation=30, ha="right", fontsize=8)
    ax.set_ylabel("exact-match delivery (%)")
    ax.set_ylim(0, 110)
    ax.grid(axis="y", alpha=0.3)
    ax.legend(fontsize=7, ncol=min(5, len(systems)), loc="upper center", bbox_to_anchor=(0.5, 1.16))
    ax.set_title(f"Same streams, {res['n']} messages a row; red: messages wrongly reported valid", fontsize=9, pad=28)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="bench_vs_ggwave", description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=100, help="messages per row (default 100)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--conditions", default=DEFAULT_CONDITIONS,
                    help="comma-separated streams.py conditions (real_0dB: every recording); default "
                    + DEFAULT_CONDITIONS.replace("%", "%%"))
    ap.add_argument("--profiles", default="normal,robust", help="Artoo profiles ('' for none)")
    ap.add_argument("--protocols", default="normal,fast,fastest", help="GGWave protocols ('' for none)")
    ap.add_argument("--models", default=None, help="Artoo models directory (default: the shipped models)")
    ap.add_argument("--json", metavar="FILE", help="also write the full results as JSON")
    ap.add_argument("--plot", metavar="PNG", help="also draw the rows as grouped bars")
    ap.add_argument("--load", metavar="JSON", nargs="+",
                    help="report (and --plot) saved --json results instead of running; several are merged")
    a = ap.parse_args(argv)
    if a.load:
        try:
            res = merge([json.loads(Path(f).read_text()) for f in a.load])
        except (OSError, ValueError, KeyError) as e:
            ap.error(f"--load: {e}")
        print(format_report(res))
        if a.plot:
            plot(res, Path(a.plot))
        return 0
    split = lambda s: [x.strip() for x in s.split(",") if x.strip()]  # noqa: E731
    profs, protos = split(a.profiles), split(a.protocols)
    for p in profs:
        if p not in profiles.PROFILES:
            ap.error(f"unknown profile {p!r}; profiles are: {', '.join(profiles.PROFILES)}")
    from exporter.baselines.ggwave_link import PROTOCOLS
    for p in protos:
        if p not in PROTOCOLS:
            ap.error(f"unknown GGWave protocol {p!r}; protocols are: {', '.join(PROTOCOLS)}")
    try:
        conds = [c.name for c in S.resolve_conditions(split(a.conditions))]
    except KeyError as e:
        ap.error(f"unknown condition {e}; see benchmarks/bench_streams.py --help")
    if a.n < 1 or not (profs or protos):
        ap.error("need --n >= 1 and at least one profile or protocol")
    res = run(a.n, a.seed, conds, profs, protos, a.models,
              log=lambda s: print(s, file=sys.stderr, flush=True))
    print(format_report(res))
    if a.json:
        Path(a.json).write_text(json.dumps(res, indent=1))
    if a.plot:
        plot(res, Path(a.plot))
    return 0


if __name__ == "__main__":
    sys.exit(main())
