"""Send one message over the Artoo acoustic link.

    python examples/send.py "<STOP> go"                # the default speaker
    python examples/send.py --device sink "hello"      # an output device: part of its name, or index
    python examples/send.py --to 2 "<GOTO> bay 3"      # to robot 2 (default: every robot)
    python examples/send.py --out m.wav "hello"        # a 16 kHz WAV file instead

Its counterpart: examples/receive_from_microphone.py (or artoo-rx).
"""
import argparse

from edge_runtime import Transmitter, audio_io

p = argparse.ArgumentParser(description="Send a message over the Artoo acoustic link.")
p.add_argument("text", help='the message, e.g. "<STOP> go" (artoo-tx --list-commands)')
p.add_argument("--device", help="output device: part of its name, or its index")
p.add_argument("--to", type=int, help="the robot it is for, 0..62 (default: broadcast)")
p.add_argument("--out", metavar="FILE.wav", help="write a WAV file instead of playing")
args = p.parse_args()

tx = Transmitter()                             # the ONNX models: models/ or $ARTOO_MODELS
wav = tx.synthesize(args.text, to=args.to)     # float32 at tx.sample_rate (16 kHz)
if args.out:
    audio_io.write_wav(args.out, wav, tx.sample_rate)
else:
    audio_io.play(wav, device=args.device, sample_rate=tx.sample_rate)
print(f"sent {args.text!r} ({len(wav) / tx.sample_rate:.1f} s)")
