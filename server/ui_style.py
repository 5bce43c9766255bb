"""The status page's style sheet and script, inlined in every page by hash.

``static/relief.css`` is put in each page's ``<head>`` as a ``<style>``
element (:data:`STYLE`) instead of a ``<link>``, and ``static/relief.js``
at the end of its ``<body>`` as a ``<script>`` element (:data:`SCRIPT`)
instead of ``<script src>``: a cold first load then needs no round trip
before its first layout (the style sheet is render blocking, and a browser
asks for it only once it starts parsing the page) nor before its
``DOMContentLoaded`` (a parser-blocking script waits for its file; on a
busy daemon that round trip was most of the first load). The
Content-Security-Policy still allows no other inline style or script: only
these two texts, by their SHA-256 (:data:`CSP_SOURCE`, :data:`SCRIPT_CSP_SOURCE`,
in ``server.api.middleware.CSP``'s ``style-src`` and ``script-src``), so a
``<style>``, a ``style=`` attribute, a ``<script>`` or an ``on...=`` handler
injected into a page does not run. Both files stay served under ``/static/``.
"""

from __future__ import annotations

import base64
import hashlib
from pathlib import Path

__all__ = ["STYLE", "CSP_SOURCE", "SCRIPT", "SCRIPT_CSP_SOURCE"]

_STATIC = Path(__file__).parent / "static"


def _inline(name: str) -> str:
    """The text of ``static/name``, checked to be safe inside its element (no ``</`` to end it early, no
    ``<!--`` to put a script's parser in its escaped state)."""
    text = (_STATIC / name).read_text(encoding="utf-8")
    for bad in ("</", "<!--"):
        if bad in text:
            raise RuntimeError(f"static/{name} must not contain {bad!r} (it is inlined in every page)")
    return text


def _source(text: str) -> str:
    """The CSP source expression that allows ``text`` inline (``'sha256-<base64>'``)."""
    return "'sha256-" + base64.b64encode(hashlib.sha256(text.encode("utf-8")).digest()).decode("ascii") + "'"


#: The style sheet's text, exactly as hashed.
STYLE = _inline("relief.css")

#: The CSP source expression that allows :data:`STYLE` inline.
CSP_SOURCE = _source(STYLE)

#: The page's script, exactly as hashed.
SCRIPT = _inline("relief.js")

#: The CSP source expression that allows :data:`SCRIPT` inline.
SCRIPT_CSP_SOURCE = _source(SCRIPT)
