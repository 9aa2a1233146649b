"""The one way the package draws and writes a figure."""

from __future__ import annotations

from pathlib import Path

from ._extras import requires


def pyplot(feature: str):
    """``matplotlib.pyplot`` on the Agg backend (figures go to files, no display needed); a
    missing matplotlib raises :class:`~faster.errors.MissingExtraError` naming ``feature``."""
    with requires("plot", feature):
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    return plt


def save_figure(fig, path: str | Path, dpi: int = 120) -> Path:
    """Tight layout, the parent directory made, a PNG at ``dpi``, the figure closed."""
    import matplotlib.pyplot as plt

    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path
