"""No experiment-log narrative in ``src/``: comments say what the code does and why; the history lives in ``docs/``.

Three kinds of line fail, each reported as ``file:line``:

- a pointer to a log entry by its ordinal heading ("Eighth session", "session 11", "11th session");
- a run letter ("run E", "runs A-E", "run N's Stage II");
- a result percentage: two compared ("70% vs 37%", "63% -> 41%", "from 70% to 92%"), one set against another
  ("43% against 70%", "vs 23%"), a success rate ("success 70%"), a task's score ("put_back_block 43%"), or a
  row of scores ("70 / 30 / 3 / 80%").

Percentages that are not results pass: a format string (``f"{100 * k:.0f}%"``), a confidence level ("95% Wilson
interval"), a share of the work ("80% of the multiply-adds", "15-25% off a pass").
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[1] / "src"
SUFFIXES = {".py", ".md", ".txt", ".toml", ".yaml", ".yml", ".json", ".cfg"}

_ORD = ("first|second|third|fourth|fifth|sixth|seventh|eighth|ninth|tenth|eleventh|twelfth|thirteenth|fourteenth|"
        "fifteenth|sixteenth|seventeenth|eighteenth|nineteenth|twentieth")
_PCT = r"\d+(?:\.\d+)?%"  # a literal number before the sign: "{x:.0f}%" has a brace there, not a digit
RULES: dict[str, re.Pattern] = {
    "an ordinal session heading": re.compile(
        rf"\b(?:{_ORD})[ -]session\b|\b\d+(?:st|nd|rd|th) session\b|\bsession (?:\d+|{_ORD})\b", re.IGNORECASE),
    "a run letter": re.compile(r"\b[Rr]uns? [A-Z](?:'s)?(?=[\s,;:.)]|$|-[A-Z]\b)"),
    "a result percentage": re.compile(
        rf"{_PCT}\s*(?:vs\.?|versus|against|->|→)\s*\d"  # 70% vs 37%, 63% -> 41%
        rf"|\b(?:vs\.?|versus|against)\s+(?:the\s+)?{_PCT}"  # against 70%
        rf"|\bfrom\s+{_PCT}\s+to\s+{_PCT}"  # from 70% to 92%
        rf"|\bsuccess(?:\s+rate)?\s*(?:of|was|is|at|=|:)?\s*{_PCT}"  # success 70%
        rf"|\b[a-z]+(?:_[a-z]+)+:?\s+{_PCT}"  # put_back_block 43%
        rf"|\b\d+(?:\.\d+)?\s*/\s*\d+(?:\.\d+)?\s*/\s*\d+(?:\.\d+)?(?:\s*/\s*\d+(?:\.\d+)?)*\s*%"),  # 70 / 30 / 3 / 80%
}


def findings(text: str, name: str = "<text>") -> list[str]:
    """``name:line: what (the line)`` for every line of ``text`` that a rule matches."""
    out = []
    for i, line in enumerate(text.splitlines(), 1):
        for what, rx in RULES.items():
            if rx.search(line):
                out.append(f"{name}:{i}: {what}: {line.strip()}")
    return out


def _source_files() -> list[Path]:
    return sorted(p for p in SRC.rglob("*") if p.is_file() and p.suffix in SUFFIXES
                  and not any(part.endswith(".egg-info") or part == "__pycache__" for part in p.parts))


def test_src_has_no_lab_notebook():
    files = _source_files()
    assert files, f"no source files under {SRC}"
    bad = [f for p in files for f in findings(p.read_text(encoding="utf-8", errors="replace"), str(p.relative_to(SRC.parent)))]
    assert not bad, ("experiment-log narrative in src/ (say what the code does and why; the history goes to docs/):\n"
                     + "\n".join(bad))


@pytest.mark.parametrize("line", [
    '# docs/stage3.md "Eighth session": more',
    "see the eleventh-session notes",
    "(docs/experiments/x.md, session 11)",
    "the 14th session",
    "(x9 vs run E, docs/stage3.md)",
    "runs A-E used the stage map",
    "on run N's Stage II",
    "observe_and_pick_up 70% vs 37% (cue swap 75% vs 23%)",
    "put_back_block fell from 63% to 41% over the same seeds",
    "the task went from 70% to 92%",
    "put_back_block 70% with it against 10-17% without",
    "gave 80 / 43 / 23 / 83% on the same Stage II",
    "success 45%",
    "30/57/37 -> 43/70/50%",
])
def test_narrative_is_caught(line):
    assert findings(line), line


@pytest.mark.parametrize("line", [
    'return f"{100 * r[\'success\'][n]:.0f}% [{100 * lo:.0f}, {100 * hi:.0f}]"',
    'lines.append(f"| *mean* | | " + " | ".join(f"**{100 * results[\'mean_success\'][n]:.1f}%**" for n in names))',
    '"""``himem eval --policy expert|CKPT_DIR --task T --episodes N``: success with a 95% Wilson interval."""',
    "# the first two conv stages (80% of the encoder's multiply-adds at 32 px) keep their Stage II weights",
    "GroupNorm run faster on: 15-25% off a forward + backward pass",
    "the session is closed; open a new PolicyClient",
    "one policy session per connection",
    "x.run(A)",
    "we run a step",
    "print(f'{name}: {100 * rate:.0f}% success')",
])
def test_code_passes(line):
    assert not findings(line), findings(line)
