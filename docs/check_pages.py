"""Load the built pages in a real headless browser (Chromium, through Qt WebEngine) with the
network cut off, and say for each page: every request that left the build folder (refused),
whether MathJax typeset every formula, and the code blocks wider than the text column.

    pip install PyQt6 PyQt6-WebEngine        # its own environment is fine: only Qt is needed
    make docs && python docs/check_pages.py [docs/_build/html] [--out docs/_build/browser.json]

Exits 1 when a page asked for the network, left a formula as TeX or has a code block that
scrolls; prints one line per page. Not part of ``make test`` (a 200 MB browser); run it when
the theme, the math or the page layout changes.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

PROBE = r"""
(() => {
  const maths = [...document.querySelectorAll('.math, span.math, div.math')];
  const raw = maths.filter(m => !m.querySelector('mjx-container')).map(m => m.textContent.slice(0, 60));
  const pres = [...document.querySelectorAll('article pre')];
  const wide = pres.filter(p => p.scrollWidth > p.clientWidth + 1).map(p => p.scrollWidth + '>' + p.clientWidth + ' ' + p.textContent.split('\n')[0].slice(0, 40));
  return JSON.stringify({maths: maths.length, typeset: document.querySelectorAll('mjx-container').length,
                         raw: raw, pre: pres.length, wide: wide,
                         mathjax: typeof MathJax !== 'undefined' && !!MathJax.startup});
})()
"""


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("root", nargs="?", default="docs/_build/html")
    p.add_argument("--out", default=None, help="write the per-page results as JSON here")
    p.add_argument("--width", type=int, default=1280, help="window width in CSS pixels (1280)")
    args = p.parse_args(argv)
    os.environ.setdefault("QT_QPA_PLATFORM", "offscreen")
    os.environ.setdefault("QTWEBENGINE_CHROMIUM_FLAGS", "--no-sandbox --disable-gpu")
    from PyQt6.QtCore import QEventLoop, QTimer, QUrl
    from PyQt6.QtWebEngineCore import QWebEngineProfile, QWebEngineUrlRequestInterceptor
    from PyQt6.QtWebEngineWidgets import QWebEngineView
    from PyQt6.QtWidgets import QApplication

    root = Path(args.root).resolve()
    pages = sorted(p for p in root.rglob("*.html") if "_static" not in p.parts and p.name not in ("genindex.html",
                                                                                                  "search.html"))
    if not pages:
        print(f"no pages under {root}: run make docs first", file=sys.stderr)
        return 2
    app = QApplication(sys.argv[:1])

    class Offline(QWebEngineUrlRequestInterceptor):
        def __init__(self):
            super().__init__()
            self.outside = []

        def interceptRequest(self, info):  # noqa: N802 (Qt's name)
            url = info.requestUrl()
            if url.scheme() not in ("file", "data", "qrc", "blob", "about"):
                self.outside.append(url.toString())
                info.block(True)

    offline = Offline()
    QWebEngineProfile.defaultProfile().setUrlRequestInterceptor(offline)
    view = QWebEngineView()
    view.resize(args.width, 900)
    view.show()  # laid out at that width (offscreen: nothing is drawn on a screen)
    results, bad = {}, 0
    for page in pages:
        offline.outside = []
        loop = QEventLoop()
        view.loadFinished.connect(loop.quit)
        view.load(QUrl.fromLocalFile(str(page)))
        loop.exec()
        view.loadFinished.disconnect(loop.quit)
        got = {}
        for _ in range(50):  # MathJax typesets after the load: poll until every formula is done (5 s at most)
            wait = QEventLoop()
            view.page().runJavaScript(PROBE, lambda value, w=wait: (got.update(json.loads(value)), w.quit()))
            wait.exec()
            if not got.get("raw"):
                break
            pause = QEventLoop()
            QTimer.singleShot(100, pause.quit)
            pause.exec()
        got["outside"] = list(offline.outside)
        name = str(page.relative_to(root))
        results[name] = got
        ok = not got["outside"] and not got["raw"] and not got["wide"]
        bad += not ok
        print(f"{'ok  ' if ok else 'FAIL'} {name}: {got['typeset']}/{got['maths']} formulas typeset, "
              f"{len(got['wide'])}/{got['pre']} code blocks wider than the column, "
              f"{len(got['outside'])} requests outside the build" + (f" {got['outside'][:2]}" if got["outside"] else "")
              + (f" raw: {got['raw'][:2]}" if got["raw"] else "") + (f" wide: {got['wide'][:2]}" if got["wide"] else ""))
    if args.out:
        Path(args.out).write_text(json.dumps(results, indent=1))
    app.quit()
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
