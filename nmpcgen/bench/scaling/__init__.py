"""``nmpcgen bench scaling``: control rate against network size (the paper's Table II and Fig. 3,
and the step times of its Table III), ours against the naive approach, on one pinned core.

``spec`` (what is measured), ``exact`` (the plant), ``loop`` (the closed loop), ``naive`` (the naive
linearisation), ``efficiency`` (the network against the least arithmetic), ``jobs`` (the builds),
``run`` (timing and records, the command), ``report`` (targets, markdown, plot).  What each step time
contains: ``benchmarks/README.md``.
"""

from .run import main, run  # noqa: F401
