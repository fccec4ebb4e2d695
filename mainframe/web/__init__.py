"""The operator web page (see :mod:`mainframe.web.server`) and who may use it (:mod:`mainframe.web.access`)."""

from mainframe.web.access import AccessError, is_loopback
from mainframe.web.server import DEFAULT_HOST, DEFAULT_PORT, OperatorPage, PageError

__all__ = ["DEFAULT_HOST", "DEFAULT_PORT", "AccessError", "OperatorPage", "PageError", "is_loopback"]
