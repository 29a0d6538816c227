"""What the browser gets as viser's page, made riskspace's: the tab title and one small script.

viser 1.1.1 serves a fixed ``index.html`` titled "Viser" and has no setting for the tab title
(``ViserServer(label=...)`` names the GUI panel only). Its client also shows a "Software WebGL
rendering detected" notice with ``autoClose: false``, so on a remote desktop or in CI it covers
the controls for good. :func:`rewrite` (called by :mod:`app.ui.guard` for every page answer)
puts ``<title>riskspace</title>`` in the page and a script that closes that notice
:data:`NOTICE_SHOWN_S` seconds after it appeared (it was shown, so it was said; then it goes).
Nothing is fetched from anywhere: the script is inline.
"""

from __future__ import annotations

import gzip
import threading

DEFAULT_TITLE = "riskspace"
NOTICE_SHOWN_S = 6.0
NOTICE_TITLE = "Software WebGL rendering detected"  # viser 1.1.1 BrowserWarning.tsx

_SCRIPT = (
    "<script>/* riskspace: close viser's software-WebGL notice once it has been shown */"
    "(function(){var seen=0,t=setInterval(function(){"
    "var ns=document.querySelectorAll('.mantine-Notification-root');"
    "for(var i=0;i<ns.length;i++){if((ns[i].textContent||'').indexOf(%(title)r)<0)continue;"
    "if(!seen){seen=Date.now();}else if(Date.now()-seen>%(ms)d){"
    "var b=ns[i].querySelector('.mantine-Notification-closeButton')||ns[i].querySelector('button');"
    "if(b){b.click();clearInterval(t);}}}},250);setTimeout(function(){clearInterval(t);},600000);})();</script>"
)

_titles: dict[int, str] = {}
_cache: dict[tuple[int, str, bool], bytes] = {}
_lock = threading.Lock()


def register_title(port: int, title: str) -> None:
    """The tab title of the viser server on ``port`` (default :data:`DEFAULT_TITLE`)."""
    with _lock:
        _titles[int(port)] = str(title)


def unregister_title(port: int) -> None:
    with _lock:
        _titles.pop(int(port), None)


def title_for(port: int) -> str:
    with _lock:
        return _titles.get(int(port), DEFAULT_TITLE)


def page_html(html: str, title: str) -> str:
    """viser's ``index.html`` with ``title`` and the notice script (idempotent)."""
    import html as H

    if "riskspace: close viser" in html:
        return html
    out = html.replace("<title>Viser</title>", f"<title>{H.escape(title)}</title>", 1)
    script = _SCRIPT % {"title": NOTICE_TITLE, "ms": int(NOTICE_SHOWN_S * 1000)}
    return out.replace("</head>", script + "</head>", 1) if "</head>" in out else out + script


def rewrite(response, port: int):
    """A viser HTTP answer with the page made riskspace's (other answers unchanged)."""
    try:
        headers = response.headers
        if not str(headers.get("Content-Type", "")).startswith("text/html") or response.status_code != 200:
            return response
        gz = headers.get("Content-Encoding") == "gzip"
        title = title_for(port)
        key = (hash(response.body), title, gz)  # viser caches the page (bytes cache their hash): rewrite once
        with _lock:
            body = _cache.get(key)
        if body is None:
            raw = gzip.decompress(response.body) if gz else response.body
            body = page_html(raw.decode("utf-8"), title).encode("utf-8")
            body = gzip.compress(body) if gz else body
            with _lock:
                if len(_cache) > 16:
                    _cache.clear()
                _cache[key] = body
        from websockets.datastructures import Headers
        from websockets.http11 import Response

        new = Headers()
        for k, v in headers.raw_items():
            new[k] = str(len(body)) if k.lower() == "content-length" else v
        return Response(response.status_code, response.reason_phrase, new, body)
    except Exception:  # noqa: BLE001 - never break the page over its title
        return response
