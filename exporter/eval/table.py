"""One results table: its rows, the bolding rule (an 'ours' cell is bold where
it beats every peer in its column, as displayed) and its markdown / JSON forms."""
from __future__ import annotations

import re
from dataclasses import dataclass, field

# What a cell shows where there is no number.
NA, NR, DASH = "n/a", "n/r", "---"   # system not available, not run in this mode, not applicable


def cell_number(text: str) -> float | None:
    """The number a cell shows ('3.1', '72%', '12.0 ms', '2.10 M'); None for n/a, n/r, ---."""
    m = re.match(r"^\s*[<~]?(-?\d+(?:\.\d+)?)", text or "")
    return float(m.group(1)) if m else None


@dataclass
class Row:
    label: str
    role: str                      # ours | ablation | peer | paper | info
    system: str = ""
    values: list = field(default_factory=list)   # float | None per column (None: no number)
    texts: list = field(default_factory=list)    # what the cell shows
    bold: list = field(default_factory=list)


@dataclass
class Table:
    key: str
    title: str
    head: str
    columns: list[str]
    better: list[str | None]       # per column: "low", "high" or None (no comparison)
    rows: list[Row]
    notes: list[str] = field(default_factory=list)

    def apply_rules(self) -> list[str]:
        """Bold an 'ours' cell where it beats every peer value in its column
        (as displayed); return one plain sentence per 'ours' row that a peer
        beats somewhere."""
        losses: dict[str, list[str]] = {}
        for r in self.rows:
            r.bold = [False] * len(self.columns)
        for c, direction in enumerate(self.better):
            if direction is None:
                continue
            peers = [(r, cell_number(r.texts[c])) for r in self.rows if r.role == "peer"]
            peers = [(r, v) for r, v in peers if v is not None]
            if not peers:
                continue
            for r in self.rows:
                if r.role != "ours":
                    continue
                v = cell_number(r.texts[c])
                if v is None:
                    continue
                better = [(p, pv) for p, pv in peers if (pv < v if direction == "low" else pv > v)]
                if not better:
                    if all((v < pv if direction == "low" else v > pv) for _, pv in peers):
                        r.bold[c] = True
                    continue
                best = min(better, key=lambda t: t[1] if direction == "low" else -t[1])
                losses.setdefault(r.label, []).append(
                    f"{self.columns[c]} ({r.texts[c]} vs {best[0].texts[c]} for {best[0].label}"
                    + (f"; {len(better)} peer rows better" if len(better) > 1 else "") + ")")
        return [f"{label} loses to a peer on: " + ", ".join(items) + "." for label, items in losses.items()]

    def markdown(self) -> str:
        losses = self.apply_rules()
        out = [f"| {self.head} | " + " | ".join(self.columns) + " |", "|---" * (len(self.columns) + 1) + "|"]
        for r in self.rows:
            label = f"_paper: {r.label}_" if r.role == "paper" else r.label
            cells = [f"**{t}**" if b else t for t, b in zip(r.texts, r.bold)]
            out.append(f"| {label} | " + " | ".join(cells) + " |")
        text = f"{self.title}\n\n" + "\n".join(out) + "\n"
        for n in self.notes:
            text += f"\n{n}\n"
        if losses:
            text += "\nWhere a peer beats us:\n\n" + "\n".join(f"- {s}" for s in losses) + "\n"
        elif any(r.role == "peer" for r in self.rows) and any(self.better):
            text += "\nNo peer beats our co-trained rows in this table.\n"
        return text

    def to_json(self) -> dict:
        return {"key": self.key, "title": self.title, "head": self.head, "columns": self.columns, "better": self.better,
                "rows": [{"label": r.label, "role": r.role, "system": r.system, "values": r.values,
                          "texts": r.texts, "bold": r.bold} for r in self.rows]}
