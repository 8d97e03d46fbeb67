"""artoo-eval: a tiny evaluation run end to end, plus the harness's rules
(message lengths, the TTS_MEL noise level, the bolding / "we lose" rule)."""
from __future__ import annotations

import json
import re

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("matplotlib")

from edge_runtime import vocab  # noqa: E402
from exporter import channel as ch  # noqa: E402
from exporter.eval import channels, cli, conditions, messages, registry  # noqa: E402
from exporter.eval.table import Row, Table, cell_number  # noqa: E402
from helpers import MODELS  # noqa: E402


def _random_checkpoint(path, seed):
    from exporter.models import ASR, TTS

    torch.manual_seed(seed)
    torch.save({"tts": TTS().state_dict(), "asr": ASR().state_dict(), "step": 0}, path)
    return path


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    d = tmp_path_factory.mktemp("eval")
    ck = _random_checkpoint(d / "random.pt", 1)
    det = _random_checkpoint(d / "detached.pt", 2)
    out = d / "out"
    rc = cli.main(["--quick", "--n", "2", "--systems", "artoo,ggwave", "--lengths", "5,60",
                  "--checkpoint", str(ck), "--detached", str(det), "--out", str(out),
                  "--threads", "1", "--no-progress"])
    assert rc == 0
    return out


def _md_tables(md: str) -> list[list[list[str]]]:
    """Markdown tables as lists of rows of cells (header row first, no separator)."""
    tables, cur = [], []
    for line in md.splitlines():
        if line.startswith("|"):
            cells = [c.strip() for c in line.strip().strip("|").split("|")]
            if not all(set(c) <= set("-") for c in cells):
                cur.append(cells)
        elif cur:
            tables.append(cur)
            cur = []
    if cur:
        tables.append(cur)
    return tables


def test_outputs_exist(tiny_run):
    out = tiny_run
    raw = json.loads((out / "results.json").read_text())
    for e in ("e1", "e2", "e3", "e4", "e5", "e6", "e7"):
        assert e in raw["results"], e
    keys = {t["key"] for t in raw["tables"]}
    assert {"e1", "e2", "e3", "e4", "e5", "e6", "e7", "e8"} <= keys
    assert raw["records"], "per-message raw results"
    cell = raw["results"]["e1"]["artoo_tts_wav"]["clean"]
    assert cell["n"] == 2 and 0 <= cell["em"] <= 100 and cell["cer"] >= 0
    pngs = list((out / "plots").glob("*.png"))
    assert len(pngs) >= 3
    md = (out / "results.md").read_text()
    for i in range(1, 9):
        assert f"Table {i} " in md, i
    for label in ("Artoo co-trained (TTS_MEL)", "Artoo co-trained (TTS_WAV)", "Artoo co-trained (PS_WAV)",
                  "Artoo untrained", "PS + detached ASR", "GGWave (normal)", "GGWave (fast)", "GGWave (fastest)",
                  "Whisper-tiny"):
        assert label in md, label
    # the real link at each profile the models decode (a checkpoint: normal and robust)
    assert "Artoo co-trained, robust profile (real link)" in md
    assert raw["results"]["e1"]["artoo_robust_rx"]["clean"]["n"] == 2
    assert raw["results"]["e3"]["artoo_robust_rx"]
    assert "do not decode the fast profile" in raw["meta"]["not_available"]["artoo_fast_rx"]
    assert "_paper: Artoo Co-trained_" in md
    assert "active-signal power over noise power" in md
    assert "gTTS" in md and "espeak-ng" in md
    for p in pngs:
        assert f"plots/{p.name}" in md


def test_bold_only_where_artoo_wins(tiny_run):
    raw = json.loads((tiny_run / "results.json").read_text())
    for t in raw["tables"]:
        peers = [r for r in t["rows"] if r["role"] == "peer"]
        for r in t["rows"]:
            for c, b in enumerate(r["bold"]):
                direction = t["better"][c]
                v = cell_number(r["texts"][c])
                pv = [cell_number(p["texts"][c]) for p in peers]
                pv = [x for x in pv if x is not None]
                expect = (r["role"] == "ours" and direction is not None and v is not None and bool(pv)
                          and all((v < x) if direction == "low" else (v > x) for x in pv))
                assert b == expect, (t["key"], r["label"], t["columns"][c])
    md = (tiny_run / "results.md").read_text()
    # Bold appears in table cells of co-trained Artoo rows only, nowhere else.
    for tab in _md_tables(md):
        for row in tab[1:]:
            if any(c.startswith("**") for c in row[1:]):
                assert row[0].startswith("Artoo co-trained"), row
    prose = "\n".join(line for line in md.splitlines() if not line.startswith("|"))
    assert "**" not in prose


def test_unavailable_system_is_reported(tmp_path):
    ck = _random_checkpoint(tmp_path / "r.pt", 3)
    out = tmp_path / "o"
    rc = cli.main(["--quick", "--n", "1", "--systems", "artoo_ps_wav,ps_detached", "--experiments", "1,5",
                  "--checkpoint", str(ck), "--detached", str(tmp_path / "missing.pt"), "--out", str(out),
                  "--threads", "1", "--no-progress"])
    assert rc == 0
    raw = json.loads((out / "results.json").read_text())
    assert "ps_detached" in raw["meta"]["not_available"]
    md = (out / "results.md").read_text()
    row = next(line for line in md.splitlines() if line.startswith("| PS + detached ASR |"))
    assert "n/a" in row


def test_rules_on_a_synthetic_table():
    rows = [Row("Artoo co-trained (TTS_WAV)", "ours", "a", [1.0, 9.0], ["1.0", "9.0"]),
            Row("Artoo untrained (TTS_WAV)", "ablation", "u", [0.0, 0.0], ["0.0", "0.0"]),
            Row("GGWave (normal)", "peer", "g", [2.0, 3.0], ["2.0", "3.0"]),
            Row("GGWave", "paper", "", [None, None], ["0.1", "0.1"])]
    t = Table("x", "T", "SNR", ["0", "5"], ["low", "low"], rows)
    losses = t.apply_rules()
    assert rows[0].bold == [True, False]
    assert rows[1].bold == [False, False] and rows[2].bold == [False, False] and rows[3].bold == [False, False]
    assert len(losses) == 1 and "loses to a peer" in losses[0] and "9.0 vs 3.0" in losses[0]
    md = t.markdown()
    assert "**1.0**" in md and "**9.0**" not in md and "Where a peer beats us" in md
    # Ties are neither a win nor a loss.
    rows = [Row("Artoo co-trained (PS_WAV)", "ours", "a", [0.0], ["0.0"]), Row("GGWave (fast)", "peer", "g", [0.0], ["0.0"])]
    t = Table("y", "T", "S", ["clean"], ["low"], rows)
    assert t.apply_rules() == [] and rows[0].bold == [False]


def test_length_messages_are_exact_and_round_trip():
    pool = messages.message_set(200, 0)
    for length in (5, 10, 60, 500):
        for j in range(3):
            ids = messages.length_message(pool, length, j, 0)
            assert len(vocab.decode(ids)) == length
            assert vocab.encode(vocab.decode(ids)) == ids
    assert messages.length_message(pool, 60, 0, 0) == messages.length_message(pool, 60, 0, 0)
    assert messages.message_set(5, 0) == messages.message_set(20, 0)[:5]


@pytest.mark.parametrize("kind", ["white", "pink", "brown", "mixed"])
def test_tts_mel_noise_matches_waveform_snr(kind):
    """The mel-domain channel adds as much noise mel power as the waveform
    channel would at the same SNR (within 0.5 dB)."""
    from edge_runtime.mel import logmel, normalize_rms
    from edge_runtime.synth import synthesize

    x = normalize_rms(synthesize(vocab.encode("<GOTO> bay 3, then <STOP>")))
    m = logmel(x)
    cond = conditions.Cond("t", "t", -15.0, kind)
    y_mel = np.expm1(channels.mel_channel(cond, m, np.random.default_rng(0), 0).astype(np.float64)).sum(1).mean()
    y_wav = ch.add_noise(x, -15.0, kind, np.random.default_rng(0))
    ref = np.expm1(logmel(y_wav).astype(np.float64)).sum(1).mean()
    assert abs(10 * np.log10(y_mel / ref)) < 0.5
    assert np.array_equal(channels.mel_channel(conditions.Cond("clean", "clean"), m, np.random.default_rng(0), 0), m)


def test_parse_systems_groups():
    assert registry.parse_systems("ggwave") == ["ggwave_normal", "ggwave_fast", "ggwave_fastest"]
    assert set(registry.parse_systems("all")) == set(registry.SYSTEMS)
    with pytest.raises(SystemExit):
        registry.parse_systems("nope")


def test_num_parses_cells():
    assert cell_number("**3.1**".strip("*")) == 3.1
    assert cell_number("72%") == 72.0 and cell_number("12.5 ms") == 12.5 and cell_number("2.10 M") == 2.1
    assert cell_number("n/a") is None and cell_number("---") is None and cell_number("n/r") is None
    assert re.match(r"^\d", "0 (no model)") and cell_number("0 (no model)") == 0.0


@pytest.mark.skipif(not (MODELS / "artoo.json").exists(), reason="models/ not exported")
def test_real_link_rows_follow_the_profiles_the_models_decode():
    """The shipped models decode fast (stretched reads): every profile gets a
    real-link row, whose air time is the Transmitter's whole transmission and
    whose clean reception is the message."""
    from edge_runtime.inference import ModelBundle
    from edge_runtime.transmitter import Transmitter
    from exporter.eval import loading

    b = ModelBundle.load(str(MODELS))
    systems, missing = {}, {}
    loading._add_real_links(b, systems, missing)
    assert list(systems) == list(registry.REAL_LINK_ROWS) and not missing
    ids = vocab.encode("<STOP> go")
    for key in ("artoo_fast_rx", "artoo_robust_rx"):
        s = systems[key]
        tx = s.transmit(ids)
        whole = Transmitter(bundle=b, profile=s.profile).synthesize_ids(ids, seq=0)
        assert len(tx.items) == 1 and tx.seconds == pytest.approx(len(whole) / 16000, abs=1e-3)
        hyp, got, extra = s.receive(tx, conditions.snr_cond(None), lambda k: np.random.default_rng(k), 0)
        assert got and extra["valid"] and hyp == ids
    assert systems["artoo_fast_rx"].transmit(ids).seconds < 0.6 * systems["artoo_tts_wav_rx"].transmit(ids).seconds
