"""The central data type: a batch of two-port S-parameters on a frequency grid."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

#: Order of the four S-parameters along the last axis of :attr:`SParameters.s`.
PARAMETERS = ("S11", "S12", "S21", "S22")
#: The Touchstone data formats :meth:`SParameters.write_touchstone` writes.
TOUCHSTONE_FORMS = ("ri", "ma", "db")


@dataclass(frozen=True)
class SParameters:
    """S-parameters of a batch of two-port networks.

    Attributes:
        freq_hz: frequency grid, shape ``[freq]``, in Hz.
        s11, s12, s21, s22: complex responses, shape ``[batch, freq]`` (linear, not dB).
    """

    freq_hz: np.ndarray
    s11: np.ndarray
    s12: np.ndarray
    s21: np.ndarray
    s22: np.ndarray

    @property
    def batch_size(self) -> int:
        return self.s11.shape[0]

    @property
    def freq_mhz(self) -> np.ndarray:
        return self.freq_hz / 1e6

    def get(self, name: str) -> np.ndarray:
        """One parameter by name ("S11", "S12", "S21" or "S22"), shape ``[batch, freq]``."""
        try:
            return {"S11": self.s11, "S12": self.s12, "S21": self.s21, "S22": self.s22}[name.upper()]
        except KeyError:
            raise ValueError(f"unknown S-parameter {name!r}; expected one of {', '.join(PARAMETERS)}") from None

    def db(self, name: str) -> np.ndarray:
        """``20·log10|S|`` in dB, shape ``[batch, freq]`` (floored at -300 dB)."""
        return 20.0 * np.log10(np.maximum(np.abs(self.get(name)), 1e-15))

    def stacked(self) -> np.ndarray:
        """All four parameters, shape ``[batch, freq, 4]`` in :data:`PARAMETERS` order."""
        return np.stack([self.s11, self.s12, self.s21, self.s22], axis=-1)

    def __getitem__(self, index) -> "SParameters":
        """Select instances along the batch axis (always keeps the batch axis)."""
        idx = np.atleast_1d(np.arange(self.batch_size)[index])
        return SParameters(self.freq_hz, self.s11[idx], self.s12[idx], self.s21[idx], self.s22[idx])

    def to_skrf(self, index: int = 0, name: str = "cftool"):
        """One instance as a :class:`skrf.Network` (2-port, 50 Ω reference)."""
        import skrf

        s = np.empty((len(self.freq_hz), 2, 2), dtype=complex)
        s[:, 0, 0], s[:, 0, 1] = self.s11[index], self.s12[index]
        s[:, 1, 0], s[:, 1, 1] = self.s21[index], self.s22[index]
        return skrf.Network(frequency=skrf.Frequency.from_f(self.freq_hz, unit="hz"), s=s, name=name)

    def write_touchstone(self, path: str | Path, index: int = 0, form: str = "ri") -> Path:
        """Write one instance as a Touchstone ``.s2p`` file; returns the path written. ``form``: ``ri``
        (real/imaginary), ``ma`` (magnitude/angle) or ``db`` (dB/angle), as network analysers export;
        every number is written in full (``repr``), so an RI file reads back bit for bit."""
        path = Path(path)
        if path.suffix.lower() != ".s2p":
            raise ValueError(f"{path}: a two-port Touchstone file must end in .s2p")
        if form not in TOUCHSTONE_FORMS:
            raise ValueError(f"Touchstone format {form!r}: expected one of {', '.join(TOUCHSTONE_FORMS)}")
        network = self.to_skrf(index, name=path.stem)
        network.write_touchstone(filename=path.stem, dir=str(path.parent or "."), form=form)
        return path
