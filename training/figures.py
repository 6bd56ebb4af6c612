"""Writing a matplotlib figure to a PNG, the one ending every figure in ``training`` shares."""

from __future__ import annotations

from pathlib import Path
from typing import Any


def save_figure(fig: Any, path: str | Path, *, dpi: int) -> Path:
    """Lay ``fig`` out, write it to ``path`` (parent folders created) and close it."""
    import matplotlib.pyplot as plt

    out = Path(path)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=dpi)
    plt.close(fig)
    return out
