"""The browser page of the service (issue 6): ``GET /`` and its static assets.

* :mod:`service.web.routes` — the page, its assets (``/ui/...``) and the compact
  binary endpoint ``GET /v1/jobs/{id}/points.bin`` that feeds the page's 3-D view.
* :mod:`service.web.binary` — the ``points.bin`` format (encoder; the decoder is in
  ``static/app.js``).
* :mod:`service.web.colours` — the colours shared by the page and ``preview.png``:
  the label palette of the PLY (:data:`volseg.output.LABEL_PALETTE`) and one
  diverging map for eigenfunctions.

The page (``static/index.html``, ``app.js``, ``viewer.js``, ``style.css``) uses only
the public API, has no third-party JavaScript and no build step, and makes no
request to any other origin.
"""
