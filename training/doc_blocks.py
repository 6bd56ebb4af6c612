"""Generated blocks in hand-written pages: the text between a start and an end marker belongs to
a command (``frontier --readme/--doc``, ``sweep --readme``), the rest of the page to people."""

from __future__ import annotations

from pathlib import Path


def put_block(
    path: str | Path, start: str, end: str, block: str, *, heading: str, new_page: str = ""
) -> Path:
    """Replace what lies between ``start`` and ``end`` in ``path`` with ``block``; without the
    markers, append ``heading`` and the marked block (to ``new_page`` if the page is absent)."""
    p = Path(path)
    text = p.read_text() if p.exists() else new_page
    section = f"{start}\n{block}{end}"
    if start in text and end in text:
        a, b = text.index(start), text.index(end) + len(end)
        text = text[:a] + section + text[b:]
    else:
        text = text.rstrip() + f"\n\n{heading}\n\n" + section + "\n"
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(text)
    return p
