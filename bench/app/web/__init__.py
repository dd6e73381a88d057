"""``magbench web``: the lab's record on a web page, read only.

Starlette with Jinja2 templates served by uvicorn (the ``web`` extra).  The pages read a
``Source`` (``source``): the bench's own journal, or (``lab_source``) the lab store.  Nothing
here writes: the pages only read, a file is served by the certificate number or run uid it
belongs to (looked up in the store), and every page carries a strict Content-Security-Policy.
"""
