"""The arbiter service: :mod:`.loop` (``flipteam arbiter``: one thread, epoll, the cores of a fleet)
and :mod:`.replay` (``flipteam replay``)."""
