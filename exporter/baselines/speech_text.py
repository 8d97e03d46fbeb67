"""Text side of the speech peer (espeak-ng -> Whisper): what is spoken for a
message, and how a transcript is mapped back to message tokens.

Pure Python (no model, no audio), so it is cheap to test.

Spoken form (transmitter, :func:`spoken_form`)
    A robot command is spoken as words behind a fixed carrier word,
    ``<STOP>`` -> "command stop", ``<GOTO>`` -> "command go to", ``<FWD>`` ->
    "command forward" (:data:`COMMAND_WORDS`).  The carrier is what makes
    the mapping back unambiguous: plain English that happens to contain a
    command word ("the door is open", "left wheel is stuck") is never turned
    into a command, and a command is recognised only right after "command".
    A reserved slot ``<R7>`` is spoken "command reserved 7".  A few symbols
    that have a spoken name are spoken by it (``@`` "at", ``#`` "number",
    ``+`` "plus", ``/`` "slash", ``_`` "underscore", ``%`` "percent");
    everything else goes to espeak-ng as it is.

Mapping back (receiver, :func:`transcript_to_message`)
    The transcript is lower-cased and split into words; a word run repeated
    three or more times in a row (Whisper's decoding loops, "hundred-hundred-
    hundred-...") is cut to one copy, and the transcript is cut to
    ``max_words`` words when a bound is given (the caller passes one from
    the audio length).  Then every carrier ("command", or what Whisper
    writes for it: "commands", "commend", "comment", "comand", "commander")
    followed by a lexicon entry becomes that command token; the lexicon
    holds each command's spoken form plus a few other spellings of it
    ("sync" / "sink" for "synchronize", "ok" for "okay", "backwards").  A
    carrier followed by a word of 3+ letters that is no entry is matched to
    the closest entry (difflib ratio >= 0.6), as a command parser on a speech
    link would (the carrier says a command is meant there); a carrier
    followed by nothing usable is dropped and the words after it stay text
    (and count as errors).  "command reserved <n>" (or a word close to
    "reserved") becomes ``<Rn>``.  One filler word Whisper inserts after the
    carrier ("the", "a", "an", "and", "uh": "command the stop") is skipped
    when a command follows it.

Comparison text (:func:`normalize_message`, both sides)
    Reference and transcript go through the same normalisation: lower case,
    accents folded, symbols to their spoken names (the same table as the
    transmitter), number words to digits ("three" -> "3", "twenty one" ->
    "21", "zero point seven" -> "0.7"), thousands separators dropped
    ("2,693" -> "2693"), a space between letters and digits ("1.6cm" ->
    "1.6 cm", "r2" -> "r 2"), and every other punctuation mark removed
    (speech does not carry punctuation; a decimal point between digits is
    kept).  Command and reserved tokens pass through unchanged.  The
    result uses only letters, digits, '.', spaces and bracketed tokens, so
    ``vocab.encode(strict=False)`` never yields ``<unk>``.  Two adjacent
    tokens are written without a space between them on both sides (speech
    cannot tell "<A> <B>" from "<A><B>").

What it costs and what it flatters
    The carrier makes every command two words of audio (the peer's chars/s
    drops).  Punctuation is not scored for this peer, and symbols are
    scored as their spoken names, so its reference is not token-for-token
    the one the other systems are scored on.  The lexicon's extra
    spellings ("weight" -> WAIT, "can" -> SCAN, "0" / "know" -> NO, "k" ->
    OK, "eric" -> ERROR, "flow" / "file" / "fellow" -> FOLLOW, "bolt" ->
    PULL, "zinc" -> SYNC, "back" -> BWD) were read off Whisper's
    transcripts of the probe "command <word> crate at dock" / "command
    <word> box" for each command, not off the evaluation messages.  A
    message whose plain text contains the word "command" followed by a
    command word would be read as that command (the corpus has none).
    Three or more identical commands in a row are cut to one by the loop
    guard.  Random character strings (the corpus's 10% with reserved slots
    and symbols) are spoken as espeak-ng reads them; no speech link carries
    them well.
"""

from __future__ import annotations

import difflib
import re
import unicodedata
from typing import Optional

from edge_runtime import vocab

CARRIER = "command"
CARRIER_HEARD = ("command", "commands", "commend", "comment", "comand", "commanded", "commander")
RESERVED_WORD = "reserved"
_FILLERS = ("the", "a", "an", "and", "uh")  # one skipped between the carrier and a command

# Spoken form of each of the 44 commands (vocab.COMMANDS order).
COMMAND_WORDS: dict[str, str] = {
    "STOP": "stop", "GO": "go", "FWD": "forward", "BWD": "backward", "LEFT": "left",
    "RIGHT": "right", "UP": "upward", "DOWN": "downward", "FAST": "fast", "SLOW": "slow",
    "HOME": "home", "GOTO": "go to", "GRAB": "grab", "DROP": "drop", "LIFT": "lift",
    "LOWER": "lower", "PUSH": "push", "PULL": "pull", "OPEN": "open", "CLOSE": "close",
    "ROTATE": "rotate", "SCAN": "scan", "POINT": "point", "REACH": "reach",
    "ACK": "affirmative", "NACK": "negative", "READY": "ready", "WAIT": "wait",
    "ALERT": "alert", "EMERG": "emergency", "STATUS": "status", "REPORT": "report",
    "YES": "yes", "NO": "no", "OK": "okay", "FAIL": "fail", "SYNC": "synchronize",
    "LEAD": "lead", "FOLLOW": "follow", "FORM": "form", "IDLE": "idle", "BUSY": "busy",
    "CHARGE": "charge", "ERROR": "error",
}
assert list(COMMAND_WORDS) == list(vocab.COMMANDS)

# Other spellings Whisper writes for a spoken command (after the carrier).
_VARIANTS: dict[str, str] = {
    "goto": "GOTO", "go-to": "GOTO", "forwards": "FWD", "backwards": "BWD", "ok": "OK",
    "o.k": "OK", "sink": "SYNC", "synch": "SYNC", "led": "LEAD", "idol": "IDLE",
    "affirmatives": "ACK", "acknowledge": "ACK", "sync": "SYNC", "synchronise": "SYNC",
    "synchronized": "SYNC", "synchronizes": "SYNC", "emergencies": "EMERG", "rights": "RIGHT", "stops": "STOP",
    "drops": "DROP", "closed": "CLOSE", "opened": "OPEN", "errors": "ERROR", "scans": "SCAN",
    "points": "POINT", "forms": "FORM", "reports": "REPORT", "charges": "CHARGE",
    "lifts": "LIFT", "pushes": "PUSH", "pulls": "PULL", "rotates": "ROTATE", "waits": "WAIT",
    "follows": "FOLLOW", "reaches": "REACH", "grabs": "GRAB", "lowers": "LOWER",
    "fails": "FAIL", "alerts": "ALERT", "negatives": "NACK",
    "upwards": "UP", "up": "UP", "downwards": "DOWN", "down": "DOWN",
    # what Whisper tiny.en writes for espeak-ng's reading of a command word
    # right after "command" (found on a probe "command <word> crate at dock"
    # per command, not on the evaluation messages)
    "weight": "WAIT", "can": "SCAN", "know": "NO", "0": "NO", "k": "OK", "eric": "ERROR",
    "back": "BWD", "flow": "FOLLOW", "file": "FOLLOW", "fellow": "FOLLOW", "bolt": "PULL", "zinc": "SYNC",
}

# spoken form (one or two words) -> command name
LEXICON: dict[str, str] = {w: c for c, w in COMMAND_WORDS.items()}
LEXICON.update(_VARIANTS)

SYMBOL_WORDS = {"@": "at", "#": "number", "+": "plus", "/": "slash", "_": "underscore", "%": "percent",
                "&": "and", "=": "equals"}

_TOKEN = re.compile(r"<([A-Za-z][A-Za-z0-9]{0,7})>")

_ONES = {"zero": 0, "oh": None, "one": 1, "two": 2, "three": 3, "four": 4, "five": 5, "six": 6,
         "seven": 7, "eight": 8, "nine": 9, "ten": 10, "eleven": 11, "twelve": 12, "thirteen": 13,
         "fourteen": 14, "fifteen": 15, "sixteen": 16, "seventeen": 17, "eighteen": 18, "nineteen": 19}
del _ONES["oh"]
_TENS = {"twenty": 20, "thirty": 30, "forty": 40, "fifty": 50, "sixty": 60, "seventy": 70, "eighty": 80,
         "ninety": 90}
_SCALES = {"hundred": 100, "thousand": 1000, "million": 1_000_000}


def _is_token(w: str) -> bool:
    return w.startswith("<") and w.endswith(">")


# ----------------------------------------------------------------------------- transmitter
def spoken_form(text: str) -> str:
    """Message text (with ``<CMD>`` / ``<Rk>`` tokens) -> what espeak-ng says."""

    def tok(m: re.Match) -> str:
        name = m.group(1).upper()
        if name in COMMAND_WORDS:
            return f" {CARRIER} {COMMAND_WORDS[name]} "
        if re.fullmatch(r"R\d{1,2}", name) and int(name[1:]) < vocab.N_RESERVED:
            return f" {CARRIER} {RESERVED_WORD} {int(name[1:])} "
        return m.group(0)

    out = _TOKEN.sub(tok, text)
    out = "".join(f" {SYMBOL_WORDS[c]} " if c in SYMBOL_WORDS else c for c in out)
    return " ".join(out.split())


# ----------------------------------------------------------------------------- normalisation
def _fold(text: str) -> str:
    t = unicodedata.normalize("NFKD", text.casefold())
    return "".join(c for c in t if not unicodedata.combining(c))


def _split_tokens(text: str) -> list[str]:
    """Words of ``text`` with bracketed tokens as their own (upper-case) words."""
    parts: list[str] = []
    pos = 0
    for m in _TOKEN.finditer(text):
        parts.append(text[pos:m.start()])
        tid = vocab.TOKEN_TO_ID.get(m.group(0).upper())
        parts.append(f" {m.group(0).upper()} " if tid is not None and tid >= vocab.FIRST_RESERVED else m.group(0))
        pos = m.end()
    parts.append(text[pos:])
    return "".join(parts).split()


def _plain_words(chunk: str) -> list[str]:
    """One non-token chunk -> normalised words (letters/digits/decimals)."""
    t = _fold(chunk)
    t = re.sub(r"(?<=\d),(?=\d{3}\b)", "", t)               # 2,693 -> 2693
    t = "".join(f" {SYMBOL_WORDS[c]} " if c in SYMBOL_WORDS else c for c in t)
    t = re.sub(r"(?<=\d)\.(?=\d)", "\x00", t)                # keep decimal points
    t = re.sub(r"[^a-z0-9\x00\s]", " ", t)                   # drop other punctuation
    t = t.replace("\x00", ".")
    t = re.sub(r"(?<=[a-z])(?=\d)|(?<=\d)(?=[a-z])", " ", t)  # 1.6cm -> 1.6 cm
    return t.split()


def _number_value(words: list[str], i: int) -> tuple[Optional[str], int]:
    """Parse a run of number words starting at ``words[i]``: (digits, next i)."""
    total, current, j, seen = 0, 0, i, False
    last = None  # kind of the last word: "ones", "tens", "scale"
    while j < len(words):
        w = words[j]
        if w in _ONES:
            if last in ("ones",) or (last == "tens" and _ONES[w] >= 10):
                break
            current += _ONES[w]
            last = "ones"
        elif w in _TENS:
            if last in ("ones", "tens"):
                break
            current += _TENS[w]
            last = "tens"
        elif w in _SCALES and seen:
            s = _SCALES[w]
            if s == 100:
                current = max(current, 1) * 100
            else:
                total += max(current, 1) * s
                current = 0
            last = "scale"
        elif w == "and" and seen and last == "scale" and j + 1 < len(words) and (
                words[j + 1] in _ONES or words[j + 1] in _TENS):
            j += 1
            continue
        else:
            break
        seen = True
        j += 1
    if not seen:
        return None, i
    value = str(total + current)
    # "point" + digit words -> decimals ("zero point seven")
    if j + 1 < len(words) and words[j] == "point" and words[j + 1] in _ONES and _ONES[words[j + 1]] < 10:
        digits = []
        k = j + 1
        while k < len(words) and words[k] in _ONES and _ONES[words[k]] < 10:
            digits.append(str(_ONES[words[k]]))
            k += 1
        value += "." + "".join(digits)
        j = k
    return value, j


def _numbers_to_digits(words: list[str]) -> list[str]:
    out: list[str] = []
    i = 0
    while i < len(words):
        w = words[i]
        if not _is_token(w):
            v, j = _number_value(words, i)
            if v is not None:
                out.append(v)
                i = j
                continue
            # "3 point 5" / "3. 5" style decimals are left alone
        out.append(w)
        i += 1
    return out


def _normal_words(text: str) -> list[str]:
    words: list[str] = []
    for w in _split_tokens(text):
        if _is_token(w) and vocab.TOKEN_TO_ID.get(w, -1) >= vocab.FIRST_RESERVED:
            words.append(w)
        else:
            words.extend(_plain_words(w))
    return _numbers_to_digits(words)


def normalize_message(text: str) -> str:
    """The comparison text of a message or of a mapped-back transcript."""
    return _join(_normal_words(text))


def _join(words: list[str]) -> str:
    """Words joined by spaces, except that two adjacent tokens touch
    ("<WAIT><DROP>"): speech cannot tell "<A> <B>" from "<A><B>", so both
    sides write a run of tokens without spaces."""
    out = ""
    for k, w in enumerate(words):
        if k and not (_is_token(w) and _is_token(words[k - 1])):
            out += " "
        out += w
    return out


# ----------------------------------------------------------------------------- receiver
def collapse_repeats(words: list[str], min_run: int = 3, max_n: int = 6) -> list[str]:
    """Cut a word n-gram (n <= max_n) repeated ``min_run`` or more times in a
    row down to one copy (Whisper's decoding loops)."""
    out = list(words)
    changed = True
    while changed:
        changed = False
        for n in range(1, max_n + 1):
            i = 0
            while i + n * min_run <= len(out):
                gram = out[i:i + n]
                k = 1
                while out[i + k * n:i + (k + 1) * n] == gram:
                    k += 1
                if k >= min_run:
                    del out[i + n:i + k * n]
                    changed = True
                i += 1
    return out


def _match_command(words: list[str], i: int) -> tuple[Optional[str], int]:
    """Lexicon entry at ``words[i:]`` (two words first): (command, next i).
    A word not in the lexicon (3+ letters) is matched to the closest entry
    (difflib ratio >= 0.6): the carrier says a command is meant here."""
    if i + 1 < len(words) and f"{words[i]} {words[i + 1]}" in LEXICON:
        return LEXICON[f"{words[i]} {words[i + 1]}"], i + 2
    if i < len(words) and words[i] in LEXICON:
        return LEXICON[words[i]], i + 1
    if i < len(words) and words[i].isalpha() and len(words[i]) >= 3 and words[i] not in CARRIER_HEARD:
        close = difflib.get_close_matches(words[i], list(LEXICON), n=1, cutoff=0.6)
        if close:
            return LEXICON[close[0]], i + 1
    return None, i


def _is_reserved_word(w: str) -> bool:
    return w == RESERVED_WORD or difflib.SequenceMatcher(None, w, RESERVED_WORD).ratio() >= 0.6


def _reserved_words(words: list[str], i: int) -> int:
    """How many words at ``words[i:]`` say "reserved": 1, or 2 when Whisper
    split it ("re-served", "re served"), else 0."""
    if i < len(words) and _is_reserved_word(words[i]):
        return 1
    if i + 1 < len(words) and words[i].isalpha() and words[i + 1].isalpha() and len(words[i]) <= 3 \
            and _is_reserved_word(words[i] + words[i + 1]):
        return 2
    return 0


def transcript_to_message(raw: str, max_words: Optional[int] = None) -> str:
    """Whisper's raw transcript -> normalised message text with command tokens."""
    words: list[str] = []
    for w in _split_tokens(raw):
        words.extend(_plain_words(w) if not _is_token(w) else [w])
    words = collapse_repeats(words)
    if max_words is not None:
        words = words[:max(1, int(max_words))]
    out: list[str] = []
    i = 0
    while i < len(words):
        if words[i] in CARRIER_HEARD and i + 1 < len(words):
            # command reserved <number> ("re-served" arrives as two words)
            k = _reserved_words(words, i + 1)
            if k:
                v, j = _number_value(words, i + 1 + k)
                if v is None and i + 1 + k < len(words) and words[i + 1 + k].isdigit():
                    v, j = words[i + 1 + k], i + 2 + k
                if v is not None and v.isdigit() and int(v) < vocab.N_RESERVED:
                    out.append(f"<R{int(v)}>")
                    i = j
                    continue
            cmd, j = _match_command(words, i + 1)
            if cmd is None and words[i + 1] in _FILLERS:  # "command the stop"
                cmd, j = _match_command(words, i + 2)
            if cmd is not None:
                out.append(f"<{cmd}>")
                i = j
                continue
        if words[i] in CARRIER_HEARD:
            # a carrier with no command after it (or before another carrier,
            # or at the end) carries nothing: it is dropped
            i += 1
            continue
        out.append(words[i])
        i += 1
    return _join(_numbers_to_digits(out))


def reference_text(text: str) -> str:
    """Comparison text of a sent message (same rules as the transcript side)."""
    return normalize_message(text)
