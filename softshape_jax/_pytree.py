"""The one way to declare a pytree field static: it fixes sizes or kinds (hashed into the compiled program),
never a traced value."""

from __future__ import annotations

import dataclasses
import functools

static_field = functools.partial(dataclasses.field, metadata={"static": True})
"""``dataclasses.field`` marked static for ``jax.tree_util.register_dataclass``."""
