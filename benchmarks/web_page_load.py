"""Project page load time with 10,000 pairs in the project.

The pair rows are written straight into a fresh project (``store_queries.fill``: a mix of
statuses, quality and EPE values; no scan is read) and the web tool is started on it. Prints the
median time of the page's API calls (7 repeats) and, when Debian's chromium and Playwright are
installed, the browser's time from navigation to the filled page (counts and the first page of
the pairs table, 5 repeats), plus paging and re-sorting the table.

    .venv/bin/python benchmarks/web_page_load.py [--pairs 10000]
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
import urllib.request
from pathlib import Path

from store_queries import fill, timed
from web_common import LAUNCH_ARGS, TOKEN, playwright_or_none, served

from app.store import Store


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pairs", type=int, default=10_000)
    args = ap.parse_args()

    from app.web.main import create_app
    from app.web.settings import Settings

    with tempfile.TemporaryDirectory() as tmp:
        projects = Path(tmp) / "projects"
        with Store.create(projects / "big") as store:
            fill(store, args.pairs)
        app = create_app(Settings(projects_dir=projects, viser_port=0, token=TOKEN))
        with served(app) as base:
            def get(url: str) -> int:
                req = urllib.request.Request(base + url, headers={"Authorization": f"Bearer {TOKEN}"})
                with urllib.request.urlopen(req) as res:  # urllib: httpx adds ~40 ms per call here
                    res.read()
                    return res.status

            print(f"{args.pairs} pairs; API calls of the project page (median of 7):")
            for label, url in (
                ("page HTML", "/projects/big"),
                ("summary", "/api/projects/big"),
                ("pairs page 1, worst quality first", "/api/projects/big/pairs?sort=quality&desc=true&limit=50"),
                ("pairs last page", f"/api/projects/big/pairs?sort=quality&desc=true&limit=50&offset={args.pairs - 50}"),
                ("pairs filtered by status, by EPE", "/api/projects/big/pairs?status=labelled&sort=epe&limit=50"),
                ("exports", "/api/projects/big/exports"),
            ):
                assert get(url) == 200, url
                print(f"  {label:<36} {1000 * timed(lambda: get(url), 7):7.1f} ms")
            _browser(base)


def _browser(base: str) -> None:
    sync_playwright = playwright_or_none()
    if sync_playwright is None:
        return
    with sync_playwright() as p:
        b = p.chromium.launch(executable_path="/usr/bin/chromium", headless=True, args=LAUNCH_ARGS)
        page = b.new_page(viewport={"width": 1100, "height": 800})
        page.goto(f"{base}/projects/big?token={TOKEN}")  # the printed link: sets the access cookie
        loads = []
        for _ in range(5):
            t = time.perf_counter()
            page.goto(f"{base}/projects/big")
            page.wait_for_selector("body[data-ready='1']")
            loads.append(time.perf_counter() - t)
            assert page.locator("tr.row").count() == 50
        t = time.perf_counter()
        first = page.locator("tr.row").first.get_attribute("data-pair")
        page.click("#next-page")
        page.wait_for_function(f"document.querySelector('tr.row').dataset.pair !== '{first}'")
        paging = time.perf_counter() - t
        t = time.perf_counter()
        page.click("th[data-sort='id']")
        page.wait_for_function("document.querySelector('tr.row').dataset.pair === '1'")
        sorting = time.perf_counter() - t
        b.close()
    print(f"browser (headless chromium): page load to filled table {1000 * statistics.median(loads):.0f} ms "
          f"(median of 5; runs {', '.join(f'{1000 * x:.0f}' for x in loads)} ms), next page {1000 * paging:.0f} ms, "
          f"re-sort {1000 * sorting:.0f} ms")


if __name__ == "__main__":
    main()
