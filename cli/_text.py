"""Text from files made safe for the terminal: control characters escaped.

Names and messages that come from input files (trial names, tissue labels,
HDF5 error messages) or from the command line are printed through
:func:`printable`, so that a trial named ``"t1\\nerror: forged"`` cannot
forge a second error line and ANSI escape sequences never reach the
terminal.  Every message, warning and table cell of the command line uses it.
"""

from __future__ import annotations

import re

__all__ = ["printable"]

# C0 and C1 control characters, DEL, the Unicode line and paragraph
# separators and the bidirectional overrides/isolates ("trojan source")
_UNSAFE = re.compile("[\x00-\x1f\x7f-\x9f\u2028\u2029\u202a-\u202e\u2066-\u2069]")


def _escape(m: re.Match[str]) -> str:
    # repr()'s spelling: \n, \t, \r, \x1b, \u2028
    return repr(m.group())[1:-1]


def printable(text: object) -> str:
    """``str(text)`` with every control character escaped as ``repr`` spells it.

    Parameters
    ----------
    text : object
        Anything; converted with :func:`str`.

    Returns
    -------
    str
        One line without control characters (ordinary non-ASCII text, such
        as ``μ`` or ``σ``, is kept).

    Examples
    --------
    >>> printable("t1\\nerror: forged line")
    't1\\\\nerror: forged line'
    >>> printable("\\x1b[31mred\\x1b[0m")
    '\\\\x1b[31mred\\\\x1b[0m'
    >>> printable("gelatin-160 σ")
    'gelatin-160 σ'
    """
    s = str(text)
    return _UNSAFE.sub(_escape, s) if _UNSAFE.search(s) else s
