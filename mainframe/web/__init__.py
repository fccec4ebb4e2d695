"""The operator web page (see :mod:`mainframe.web.server`)."""

from mainframe.web.server import DEFAULT_HOST, DEFAULT_PORT, OperatorPage, PageError, is_loopback

__all__ = ["DEFAULT_HOST", "DEFAULT_PORT", "OperatorPage", "PageError", "is_loopback"]
