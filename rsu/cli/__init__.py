"""Command-line interface of the edge unit (``rsu ...``)."""
