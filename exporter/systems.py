"""The systems artoo-eval compares (exporter/evaluate.py) and labels in its
tables and plots (exporter/eval_plots.py)."""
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
EXTRA_SYSTEMS: dict[str, tuple[str, str, str]] = {
    "artoo_tts_wav_rx": ("Artoo co-trained (TTS_WAV, real link)", "ours", "artoo"),
    "detached_tts_mel": ("TTS_MEL + detached", "ablation", "artoo"),
    "detached_tts_wav": ("TTS_WAV + detached", "ablation", "artoo"),
}
ALL_SYSTEMS = {**SYSTEMS, **EXTRA_SYSTEMS}
