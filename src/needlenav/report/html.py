"""One self-contained HTML page: inline CSS, plotly's bundled JavaScript, figures as JSON.

Nothing is fetched at view time — no CDN, no fonts, no images by URL — so the file opens
offline and can be mailed or archived as it is. Plotly's JavaScript (the copy the
installed ``plotly`` Python package ships, ``plotly.offline.get_plotlyjs()``) is inlined
once; each figure is its JSON (NumPy arrays travel as base64 typed arrays) and one
``Plotly.newPlot`` call. When every figure has been drawn the page sets
``window.needlenavReady = true`` (the browser test and the timing wait for it); a figure
that fails to draw is reported on the page and in the console.
"""

from __future__ import annotations

import html
import json
from dataclasses import dataclass, field

from plotly.offline import get_plotlyjs

CSS = """
body { font-family: -apple-system, "Segoe UI", Helvetica, Arial, sans-serif; margin: 0 auto;
       max-width: 1360px; padding: 12px 20px 40px; color: #1d1d1f; background: #fff; }
h1 { font-size: 22px; margin: 8px 0 4px; }
h2 { font-size: 17px; margin: 22px 0 6px; border-bottom: 1px solid #ddd; padding-bottom: 3px; }
p.note, div.note { color: #555; font-size: 13px; margin: 4px 0 8px; }
table { border-collapse: collapse; font-size: 12.5px; margin: 6px 0; }
th, td { border: 1px solid #d4d4d4; padding: 3px 7px; text-align: right; white-space: nowrap; }
th { background: #f3f3f3; } td.left, th.left { text-align: left; }
td.wrap { white-space: normal; text-align: left; max-width: 1000px; }
tr.best td { background: #ffe3f7; font-weight: 600; }
dl.facts { display: grid; grid-template-columns: max-content auto; gap: 2px 14px; font-size: 13px; margin: 6px 0; }
dl.facts dt { color: #555; } dl.facts dd { margin: 0; }
.figure { margin: 6px 0 2px; }
.error { color: #b00020; font-weight: 600; }
"""


@dataclass(frozen=True)
class Figure:
    """A plotly figure (``plotly.graph_objects.Figure``) to draw in a div of its own."""

    div_id: str
    figure: object
    caption: str = ""
    height_px: int = 500


@dataclass(frozen=True)
class Html:
    """A fragment of HTML, inserted as it is (callers escape what they put in)."""

    text: str


@dataclass(frozen=True)
class Section:
    title: str
    blocks: tuple = field(default_factory=tuple)


def esc(value) -> str:
    return html.escape(str(value), quote=True)


def table(columns, rows, *, highlight: int | None = None, left_columns=(), wrap_columns=()) -> Html:
    """An HTML table; ``rows`` are sequences of already formatted cells (escaped here)."""
    head = "".join(f'<th class="{"left" if i in left_columns else ""}">{esc(c)}</th>'
                   for i, c in enumerate(columns))
    body = []
    for r, row in enumerate(rows):
        cls = ' class="best"' if r == highlight else ""
        cells = "".join(f'<td class="{"wrap" if i in wrap_columns else "left" if i in left_columns else ""}">'
                        f'{esc(c)}</td>' for i, c in enumerate(row))
        body.append(f"<tr{cls}>{cells}</tr>")
    return Html(f"<table><thead><tr>{head}</tr></thead><tbody>{''.join(body)}</tbody></table>")


def facts(pairs) -> Html:
    """A two-column definition list of (name, value) pairs."""
    items = "".join(f"<dt>{esc(k)}</dt><dd>{esc(v)}</dd>" for k, v in pairs)
    return Html(f'<dl class="facts">{items}</dl>')


def note(text: str) -> Html:
    return Html(f'<p class="note">{esc(text)}</p>')


def _plotly_js() -> str:
    # a literal "</script>" inside the bundle would end the script element early
    return get_plotlyjs().replace("</script>", "<\\/script>")


def render_page(title: str, subtitle: str, sections: list[Section]) -> str:
    """The whole page as a string."""
    body: list[str] = [f"<h1>{esc(title)}</h1>", f'<p class="note">{esc(subtitle)}</p>']
    figures: list[Figure] = []
    for section in sections:
        body.append(f"<h2>{esc(section.title)}</h2>")
        for block in section.blocks:
            if isinstance(block, Figure):
                figures.append(block)
                body.append(f'<div class="figure" id="{esc(block.div_id)}" '
                            f'style="height:{int(block.height_px)}px"></div>')
                if block.caption:
                    body.append(f'<p class="note">{esc(block.caption)}</p>')
            elif isinstance(block, Html):
                body.append(block.text)
            else:  # pragma: no cover - programming error
                raise TypeError(f"unknown block {type(block).__name__}")
    specs = []
    for fig in figures:
        spec = json.loads(fig.figure.to_json())
        specs.append({"id": fig.div_id, "data": spec.get("data", []), "layout": spec.get("layout", {})})
    # "</" inside JSON strings (hover text) must not close the script element
    payload = json.dumps(specs, separators=(",", ":")).replace("</", "<\\/")
    script = (
        "(function(){\n"
        f"const figures = {payload};\n"
        "const config = {responsive: true, displaylogo: false};\n"
        "const drawn = figures.map(function(f){\n"
        "  return Plotly.newPlot(f.id, f.data, f.layout, config).catch(function(err){\n"
        "    const div = document.getElementById(f.id);\n"
        "    div.innerHTML = '<p class=\"error\">this figure could not be drawn: ' + String(err) + '</p>';\n"
        "    console.error('needlenav report: figure ' + f.id + ' failed: ' + err);\n"
        "    throw err;\n"
        "  });\n"
        "});\n"
        "Promise.all(drawn).then(function(){ window.needlenavReady = true; },\n"
        "                        function(){ window.needlenavFailed = true; });\n"
        "})();"
    )
    return (
        "<!DOCTYPE html>\n<html lang=\"en\">\n<head>\n<meta charset=\"utf-8\">\n"
        f"<title>{esc(title)}</title>\n<style>{CSS}</style>\n"
        f"<script>{_plotly_js()}</script>\n</head>\n<body>\n"
        + "\n".join(body)
        + f"\n<script>{script}</script>\n</body>\n</html>\n"
    )
