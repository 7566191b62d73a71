"""The one progress bar of both packages: tqdm on stderr, with rate and ETA.

Every long job (simulating, training, evaluating, a sweep) shows one, and a
disabled bar (another process than the first, `--no-progress`, tests) is a
no-op, so callers never branch on it. It lives beside `cli`, the other helper
both packages share, because tfds_cloudgripper must not import vot_jax.
"""

from __future__ import annotations

import sys

from tqdm import tqdm


class Progress:
  """`total` units of work, `initial` of them done already (a resumed job)."""

  def __init__(self, total: int, *, desc: str, unit: str, initial: int = 0,
               enabled: bool = True):
    self._bar = tqdm(total=total, initial=initial, desc=desc, unit=unit, dynamic_ncols=True,
                     disable=not enabled, file=sys.stderr)

  def update(self, n: int = 1, postfix: str | None = None) -> None:
    """`n` more units done; `postfix` (e.g. the latest loss) shown after the bar."""
    if postfix is not None:
      self._bar.set_postfix_str(postfix, refresh=False)
    self._bar.update(n)

  def write(self, text: str) -> None:
    """A line above the bar, without breaking it."""
    self._bar.write(text, file=sys.stderr)

  def close(self) -> None:
    self._bar.close()

  def __enter__(self) -> Progress:
    return self

  def __exit__(self, *exc) -> None:
    self.close()
