"""The process's open-file limit, raised at start so that the connection caps, not the limit, bound
the open sockets: every connection is a file descriptor, and past RLIMIT_NOFILE the server cannot
accept at all (good clients included) instead of refusing the connections over its caps.
"""

from __future__ import annotations

import resource

HEADROOM = 512
"""Descriptors beyond the connection caps: the model's files, the listeners, pipes, threads' eventfds."""


def raise_open_file_limit(needed: int) -> int:
    """Raise the soft RLIMIT_NOFILE to `needed` if it is lower (never above the hard limit, never lowered);
    the soft limit in force afterwards."""
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    if soft == resource.RLIM_INFINITY or soft >= needed:
        return soft if soft != resource.RLIM_INFINITY else needed
    target = needed if hard == resource.RLIM_INFINITY else min(needed, hard)
    if target > soft:
        try:
            resource.setrlimit(resource.RLIMIT_NOFILE, (target, hard))
            soft = target
        except (ValueError, OSError):
            pass
    return soft
