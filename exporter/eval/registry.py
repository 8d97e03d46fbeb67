"""The systems artoo-eval compares: key -> label, role and count group, the
groups --systems accepts, and the one limit of a peer the plan and tables
both need. Read by the runner's setup, the tables and the plots."""
from __future__ import annotations

# key -> (label, role, count group). role: ours (co-trained, may be bolded),
# ablation (ours, never bolded), peer.
SYSTEMS: dict[str, tuple[str, str, str]] = {
    "artoo_tts_mel": ("Artoo co-trained (TTS_MEL)", "ours", "artoo"),
    "artoo_tts_wav": ("Artoo co-trained (TTS_WAV)", "ours", "artoo"),
    "artoo_ps_wav": ("Artoo co-trained (PS_WAV)", "ours", "artoo"),
    "artoo_untrained": ("Artoo untrained (TTS_WAV)", "ablation", "untrained"),
    "ps_detached": ("PS + detached ASR", "ablation", "artoo"),
    "ggwave_normal": ("GGWave (normal)", "peer", "ggwave"),
    "ggwave_fast": ("GGWave (fast)", "peer", "ggwave"),
    "ggwave_fastest": ("GGWave (fastest)", "peer", "ggwave"),
    "whisper_tiny": ("Whisper-tiny + espeak-ng", "peer", "whisper"),
}
# Rows that are not --systems choices: they come with a main system.
EXTRA_SYSTEMS: dict[str, tuple[str, str, str]] = {
    "artoo_tts_wav_rx": ("Artoo co-trained (TTS_WAV, real link)", "ours", "artoo"),
    "artoo_fast_rx": ("Artoo co-trained, fast profile (real link)", "ours", "artoo"),
    "artoo_robust_rx": ("Artoo co-trained, robust profile (real link)", "ours", "artoo"),
    "detached_tts_mel": ("TTS_MEL + detached", "ablation", "artoo"),
    "detached_tts_wav": ("TTS_WAV + detached", "ablation", "artoo"),
}
ALL_SYSTEMS = {**SYSTEMS, **EXTRA_SYSTEMS}
# The real-link rows (they come with artoo_tts_wav), in table order, and the
# speaking-rate profile (edge_runtime.profiles) each one's transmitter uses:
# the normal row frames as the oracle rows do; the others speak through the
# real Transmitter, where the bundle decodes their profile.
REAL_LINK_ROWS: dict[str, str] = {"artoo_tts_wav_rx": "normal", "artoo_fast_rx": "fast", "artoo_robust_rx": "robust"}

MAIN_ROWS = list(SYSTEMS)
GROUPS = {
    "artoo": ["artoo_tts_mel", "artoo_tts_wav", "artoo_ps_wav", "artoo_untrained", "ps_detached"],
    "ggwave": ["ggwave_normal", "ggwave_fast", "ggwave_fastest"],
    "whisper": ["whisper_tiny"],
}
GROUPS["all"] = GROUPS["artoo"] + GROUPS["ggwave"] + GROUPS["whisper"]

GGWAVE_MAX_CHARS = 140  # ggwave's payload limit, in bytes


def parse_systems(spec: str) -> list[str]:
    """A --systems value (comma list of keys and groups) -> system keys, in
    order, without repeats; SystemExit on an unknown name."""
    out: list[str] = []
    for s in spec.split(","):
        s = s.strip()
        if not s:
            continue
        keys = GROUPS.get(s, [s])
        for k in keys:
            if k not in SYSTEMS:
                raise SystemExit(f"unknown system {k!r}; choose from {', '.join(list(GROUPS) + MAIN_ROWS)}")
            if k not in out:
                out.append(k)
    return out
