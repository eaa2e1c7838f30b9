"""Headless Chromium for the report pages: print-to-PDF (`report --pdf`) and the tests' render checks.

Chromium is an optional system package (Debian's `chromium`); where it is missing, --pdf says how to get
it. Every run uses a throw-away profile and no network services, so it works offline and leaves nothing.
"""

from __future__ import annotations

import shutil
import subprocess
import tempfile
from pathlib import Path

from collector.errors import UserError

NAMES = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")
INSTALL_HINT = "install it with `apt-get install chromium` (Debian/Ubuntu)"
# headless, no sandbox (root in CI containers), no GPU, nothing fetched from the network
FLAGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
         "--disable-component-update", "--disable-sync", "--no-first-run", "--disable-extensions")


def find() -> str | None:
    """The Chromium executable on PATH (Debian's name first), None when there is none."""
    return next((p for n in NAMES if (p := shutil.which(n))), None)


def require() -> str:
    """The Chromium executable, or a one-line error saying how to get it."""
    exe = find()
    if exe is None:
        raise UserError(f"--pdf needs headless Chromium, which is not installed: {INSTALL_HINT}; the HTML "
                        "report needs no browser (drop --pdf)")
    return exe


def run(exe: str, args: list[str], timeout_s: float = 120.0) -> subprocess.CompletedProcess:
    """Chromium with FLAGS, a fresh profile and args; one-line error when it fails or hangs."""
    with tempfile.TemporaryDirectory(prefix="localcal-chromium-") as profile:
        cmd = [exe, *FLAGS, f"--user-data-dir={profile}", *args]
        try:
            r = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s, check=False)
        except subprocess.TimeoutExpired:
            raise UserError(f"headless Chromium did not finish within {timeout_s:g} s") from None
    if r.returncode != 0:
        tail = " ".join((r.stderr or "").split())[-200:]
        raise UserError(f"headless Chromium failed (exit {r.returncode}): {tail}")
    return r


def print_pdf(html_path: Path, pdf_path: Path, exe: str | None = None) -> Path:
    """The page printed to PDF as Chromium prints it (backgrounds kept, no header or footer), written
    beside a temporary name and renamed (never half-written)."""
    exe = exe or require()
    tmp = pdf_path.with_name(f".{pdf_path.name}.tmp")
    tmp.unlink(missing_ok=True)
    try:
        run(exe, [f"--print-to-pdf={tmp}", "--no-pdf-header-footer",
                  "--run-all-compositor-stages-before-draw", Path(html_path).resolve().as_uri()])
        if not tmp.is_file() or tmp.read_bytes()[:5] != b"%PDF-":
            raise UserError(f"headless Chromium wrote no PDF for {html_path}")
        tmp.replace(pdf_path)
    finally:
        tmp.unlink(missing_ok=True)
    return pdf_path
