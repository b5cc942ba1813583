"""The one HTML page template of the reports (the run's report.html, the sweep's summary.html):
self-contained pages, figures embedded as PNG data."""
from __future__ import annotations

import base64
import html

CSS = """
body { font-family: system-ui, -apple-system, Segoe UI, sans-serif; margin: 1.5rem auto; max-width: 1300px; padding: 0 1rem; color: #222; }
h1 { font-size: 1.5rem; } h2 { font-size: 1.15rem; margin-top: 2rem; border-bottom: 1px solid #ddd; }
table { border-collapse: collapse; margin: .5rem 0; font-size: .9rem; }
td, th { border: 1px solid #ddd; padding: .25rem .6rem; text-align: right; }
th { background: #f6f6f6; text-align: left; }
td.best, .ok { background: #e6f4ea; } td.best { font-weight: 600; } .bad { background: #fde8e8; } .cons { background: #fff4d6; }
figure { margin: 1rem 0; } img { max-width: 100%; border: 1px solid #eee; }
figcaption { color: #666; font-size: .85rem; }
.warn { color: #a00; } .grid { display: flex; gap: 2rem; flex-wrap: wrap; align-items: flex-start; }
details pre { font-size: .8rem; background: #f8f8f8; padding: .5rem; overflow: auto; max-height: 20rem; }
.foot { color: #888; font-size: .8rem; }
"""


def figures_html(figs: dict) -> str:
    """name -> PNG bytes, as embedded <figure> blocks."""
    return "".join(f"<figure><img alt='{html.escape(n)}' src='data:image/png;base64,{base64.b64encode(d).decode()}'>"
                   f"<figcaption>{html.escape(n)}</figcaption></figure>" for n, d in figs.items())


def page(title: str, body: str, extra_css: str = "") -> str:
    """A whole page: ``title`` (escaped here) in the head and as the heading, ``body`` as is."""
    t = html.escape(title)
    return (f'<!doctype html>\n<html lang="en"><head><meta charset="utf-8"><title>{t}</title>\n'
            f'<meta name="viewport" content="width=device-width, initial-scale=1">\n'
            f"<style>{CSS}{extra_css}</style></head><body>\n<h1>{t}</h1>\n{body}\n</body></html>\n")
