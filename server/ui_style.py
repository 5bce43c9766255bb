"""The status page's style sheet, inlined in every page by hash.

``static/relief.css`` is put in each page's ``<head>`` as a ``<style>``
element (:data:`STYLE`) instead of a ``<link>``: a cold first load then
needs no round trip before the first layout (the style sheet is render
blocking, and a browser asks for it only once it starts parsing the page).
The Content-Security-Policy still allows no inline style: only this one
text, by its SHA-256 (:data:`CSP_SOURCE`, in
``server.api.middleware.CSP``'s ``style-src``), so a ``<style>`` or a
``style=`` attribute injected into a page does not apply. The file stays
served under ``/static/relief.css``.
"""

from __future__ import annotations

import base64
import hashlib
from pathlib import Path

__all__ = ["STYLE", "CSP_SOURCE"]

#: The style sheet's text, exactly as hashed.
STYLE = (Path(__file__).parent / "static" / "relief.css").read_text(encoding="utf-8")
if "</" in STYLE:  # would end the <style> element early
    raise RuntimeError("static/relief.css must not contain '</'")

#: The CSP source expression that allows :data:`STYLE` inline (``'sha256-<base64>'``).
CSP_SOURCE = "'sha256-" + base64.b64encode(hashlib.sha256(STYLE.encode("utf-8")).digest()).decode("ascii") + "'"
