"""Replace one generated section of a Markdown file (BENCHMARKS.md) between its begin/end markers."""

from __future__ import annotations

from pathlib import Path


def replace_section(path: Path, begin: str, end: str, body: str) -> None:
    """Write `begin`, `body`, `end` in place of the current block between the markers; append the
    block (after a `# Benchmarks` title if the file is new) when the markers are absent."""
    block = f"{begin}\n{body.rstrip(chr(10))}\n{end}\n"
    text = path.read_text() if path.is_file() else "# Benchmarks\n"
    if begin in text and end in text:
        head, rest = text.split(begin, 1)
        tail = rest.split(end, 1)[1].lstrip("\n")
        text = head + block + ("\n" + tail if tail else "")
    else:
        text = text.rstrip("\n") + "\n\n" + block
    path.write_text(text)
