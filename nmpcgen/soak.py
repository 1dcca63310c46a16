"""``python -m nmpcgen.soak``: the soak benchmark, kept at its old command; the code is
:mod:`nmpcgen.bench.soak`."""

from .bench.soak import main, rss_kib, run  # noqa: F401

if __name__ == "__main__":
    raise SystemExit(main())
