"""The docs' screenshots of `mddpg dashboard`: its runs page, a run page and a study page
over the paper study's shipped databases, in headless Chromium (docs/images/).

    .venv/bin/python experiments/dashboard_screenshots.py
"""

from __future__ import annotations

import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from tests.browser import chromium, dashboard  # noqa: E402

STUDY = ROOT / "experiments" / "paper" / "paper.toml"
OUT = ROOT / "docs" / "images"
SHOTS = {  # file -> (page, window height)
    "dashboard-runs.png": ("/", 900),
    "dashboard-run.png": ("/db/0/run/30", 1500),  # a multi run on Pendulum-v1, 3 agents
    "dashboard-study.png": ("/study/0", 2150),
    "dashboard-tuning.png": ("/study/0/tuning", 900),
}


def main() -> None:
    from selenium.webdriver.support.ui import WebDriverWait

    OUT.mkdir(exist_ok=True)
    with dashboard("--study", str(STUDY)) as url, chromium(1400, 900) as browser:
        for name, (page, height) in SHOTS.items():
            browser.set_window_size(1400, height)
            browser.get(url + page)
            WebDriverWait(browser, 600).until(
                lambda b: b.execute_script("return window.drawnAt !== undefined")
            )
            browser.execute_script("document.getElementById('status').textContent = 'live'")
            browser.save_screenshot(str(OUT / name))
            print(f"wrote {OUT / name}")


if __name__ == "__main__":
    main()
