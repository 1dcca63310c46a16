"""The benchmarks: ``qp`` (``nmpcgen bench qp``), ``scaling`` (``nmpcgen bench scaling``),
``soak`` (``python -m nmpcgen.soak``) and ``linearizer`` (``python -m nmpcgen.bench.linearizer``).
Their results and notes live in ``benchmarks/``.
"""


def __getattr__(name):  # the old flat module nmpcgen.bench is nmpcgen.bench.qp now
    import importlib
    import warnings

    qp = importlib.import_module(".qp", __name__)
    if name.startswith("__") or not hasattr(qp, name):
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    warnings.warn(
        f"nmpcgen.bench.{name} moved to nmpcgen.bench.qp.{name}; import it from there", DeprecationWarning, stacklevel=2
    )
    return getattr(qp, name)
