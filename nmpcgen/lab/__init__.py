"""The lab: the experiments around the compiler, none of which a generated solver needs.

``sim`` (the simplified quadrotor simulator), ``plant`` (the plant protocol), ``trajectories``
(references), ``experiment`` (closed-loop flights), ``learn`` (data collection, datasets, training),
``evaluate`` (``nmpcgen eval``, the tracking table) and ``demo`` (``nmpcgen demo``).
"""
