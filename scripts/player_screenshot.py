"""A screenshot of the report's trajectory player, taken by headless Chromium.

The player is drawn alone (:func:`neuroflock.workflows.player.player_page`, the same
markup, data and script as in the report's ``index.html``) from the evaluation folders of
a ``neuroflock reproduce`` output, opened at one run and frame, and saved as a 256-colour
PNG (docs/player.png comes from here)::

    python scripts/player_screenshot.py runs/report obstacles/dnc-obstacles-dnn/0/120 \\
        docs/player.png
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import tempfile
from pathlib import Path

from PIL import Image

from neuroflock.workflows.player import player_data, player_page


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("out", type=Path, help="a reproduce output folder (with eval/)")
    p.add_argument("at", help="EVALUATION/CONTROLLER/RUN/FRAME to open")
    p.add_argument("png", type=Path, help="the screenshot to write")
    p.add_argument("--size", default="1100,690", help="window width,height in pixels")
    args = p.parse_args()
    exe = shutil.which("chromium") or shutil.which("chromium-browser")
    if exe is None:
        raise SystemExit("player_screenshot: chromium not found")
    folders = {
        f.name: f
        for f in sorted((args.out / "eval").iterdir())
        if (f / "evaluation.json").is_file()
    }
    labels = {
        k: list(json.loads((f / "evaluation.json").read_text())["rows"]) for k, f in folders.items()
    }
    with tempfile.TemporaryDirectory() as tmp:
        page = Path(tmp) / "player.html"
        page.write_text(player_page(player_data(folders, labels)))
        shot = Path(tmp) / "shot.png"
        subprocess.run(
            [
                exe,
                "--headless",
                "--no-sandbox",
                "--disable-gpu",
                f"--user-data-dir={Path(tmp) / 'profile'}",
                f"--window-size={args.size}",
                "--virtual-time-budget=5000",
                f"--screenshot={shot}",
                f"{page.as_uri()}#player={args.at}",
            ],
            capture_output=True,
            timeout=120,
            check=True,
        )
        with Image.open(shot) as im:
            im.convert("RGB").quantize(256).save(args.png, optimize=True)
    print(f"wrote {args.png} ({args.png.stat().st_size:,} bytes)")


if __name__ == "__main__":
    main()
