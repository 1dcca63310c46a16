"""Parameter-slot layout of the Taylor model of the residual network (docs/design.md, "The slots").

For node k the network ``y = g(z)`` is replaced by

    g(z) ≈ gbar + J (z - zbar) + 1/2 [ (z - zbar)^T H_i (z - zbar) ]_i

and the slots of one node are packed, in this order, into one vector of length ``nslot``:

    zbar  (n_in)
    gbar  (n_out)
    J     (n_out * n_in)           column-major: J[i, j] at  off_J + i + n_out * j
    H     (n_out * n_in * n_in)    order 2 only: H[i, j, l] at off_H + i*n_in*n_in + j + n_in*l

This object is the single source of these offsets: the Python packing, the C ``#define`` s and the
manifest all read it.  Node k's slots start at ``k * nslot`` in the N x nslot slot buffer.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class SlotLayout:
    n_in: int
    n_out: int
    order: int = 1

    def __post_init__(self):
        if self.order not in (0, 1, 2):
            raise ValueError(f"order must be 0 (no residual), 1 or 2, got {self.order!r}")
        if self.order and (self.n_in < 1 or self.n_out < 1):
            raise ValueError("n_in and n_out must be positive for a residual")

    @classmethod
    def none(cls) -> "SlotLayout":
        """Layout of a nominal solver: no slots."""
        return cls(0, 0, 0)

    # offsets ---------------------------------------------------------------------------------
    @property
    def off_zbar(self) -> int:
        return 0

    @property
    def off_gbar(self) -> int:
        return self.n_in

    @property
    def off_J(self) -> int:
        return self.n_in + self.n_out

    @property
    def off_H(self) -> int:
        return self.off_J + self.n_out * self.n_in

    @property
    def size_H(self) -> int:
        return self.n_out * self.n_in * self.n_in if self.order == 2 else 0

    @property
    def nslot(self) -> int:
        if self.order == 0:
            return 0
        return self.off_H + self.size_H

    # packing ---------------------------------------------------------------------------------
    def pack(self, zbar, gbar, J, H=None, out=None) -> np.ndarray:
        """Pack per-node arrays (leading dimension N) into an (N, nslot) array.

        ``zbar`` (N, n_in), ``gbar`` (N, n_out), ``J`` (N, n_out, n_in), ``H`` (N, n_out, n_in, n_in)."""
        zbar = np.asarray(zbar, dtype=float)
        N = zbar.shape[0]
        if out is None:
            out = np.empty((N, self.nslot))
        out[:, self.off_zbar : self.off_gbar] = zbar
        out[:, self.off_gbar : self.off_J] = np.asarray(gbar, dtype=float)
        J = np.asarray(J, dtype=float)
        out[:, self.off_J : self.off_H] = J.transpose(0, 2, 1).reshape(N, -1)  # column-major per node
        if self.order == 2:
            if H is None:
                raise ValueError("order-2 layout needs H")
            H = np.asarray(H, dtype=float)
            out[:, self.off_H :] = H.transpose(0, 1, 3, 2).reshape(N, -1)
        return out

    def unpack(self, slots):
        """Inverse of :meth:`pack`: returns (zbar, gbar, J, H or None)."""
        s = np.asarray(slots, dtype=float).reshape(-1, self.nslot)
        N = s.shape[0]
        zbar = s[:, self.off_zbar : self.off_gbar]
        gbar = s[:, self.off_gbar : self.off_J]
        J = s[:, self.off_J : self.off_H].reshape(N, self.n_in, self.n_out).transpose(0, 2, 1)
        H = None
        if self.order == 2:
            H = s[:, self.off_H :].reshape(N, self.n_out, self.n_in, self.n_in).transpose(0, 1, 3, 2)
        return zbar, gbar, J, H

    def to_dict(self) -> dict:
        return {
            "order": self.order,
            "n_in": self.n_in,
            "n_out": self.n_out,
            "nslot": self.nslot,
            "offsets": {
                "zbar": self.off_zbar,
                "gbar": self.off_gbar,
                "J": self.off_J,
                "H": self.off_H if self.order == 2 else None,
            },
            "J_order": "column-major: J[i,j] at J + i + n_out*j",
            "H_order": "H[i,j,l] at H + i*n_in*n_in + j + n_in*l" if self.order == 2 else None,
        }

    def c_defines(self, prefix: str) -> list[tuple[str, int]]:
        """(macro, value) pairs for the generated header."""
        P = prefix.upper()
        out = [
            (f"{P}_RESIDUAL_ORDER", self.order),
            (f"{P}_NIN", self.n_in),
            (f"{P}_NOUT", self.n_out),
            (f"{P}_NSLOT", self.nslot),
        ]
        if self.order:
            out += [(f"{P}_SLOT_ZBAR", self.off_zbar), (f"{P}_SLOT_GBAR", self.off_gbar), (f"{P}_SLOT_J", self.off_J)]
            if self.order == 2:
                out.append((f"{P}_SLOT_H", self.off_H))
        return out
