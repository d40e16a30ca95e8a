"""What error messages may show a client: its own input only shortened, no server path, no storage key.

A status message travels in the response's trailing metadata, which clients cap (8 KiB by default): a
message echoing a 100,000-character field would turn the answer into RESOURCE_EXHAUSTED. Every message
that echoes client input goes through `echo`, and every status message through `public_message`.
"""

from __future__ import annotations

import re

ECHO_CHARS = 64  # of one echoed client value
MAX_MESSAGE_CHARS = 1000  # of a whole status message

# an absolute filesystem path (at least two segments, not part of a relative path or a URL); the last
# segment, a file name such as 000001.jpg or scan.json, stays so the message still says which file
_ABS_PATH = re.compile(r"(?<![\w.:/~-])/(?:[\w.@+~-]+/)+(?=[\w.@+~-]*)")
_STORE_KEY = re.compile(r"\bobjects/[A-Za-z0-9._/-]*")


def echo(value: object, limit: int = ECHO_CHARS) -> str:
    """repr() of a client value, shortened to `limit` characters with its full length noted."""
    text = str(value)
    if len(text) <= limit:
        return repr(text)
    return f"{text[:limit]!r}... ({len(text)} characters)"


def redact(message: str) -> str:
    """`message` without absolute paths (their directories become '.../') or storage keys."""
    return _STORE_KEY.sub("<stored object>", _ABS_PATH.sub(".../", message))


def public_message(message: str, limit: int = MAX_MESSAGE_CHARS) -> str:
    """A status message as a client may see it: redacted and at most `limit` characters."""
    message = redact(message)
    return message if len(message) <= limit else message[: limit - 3] + "..."
