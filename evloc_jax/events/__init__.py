"""evloc_jax.events: event streams, windows and the event representations (method.md §1 and 3).

Every representation is ``fn(x, y, t, p, *, height, width, ..., valid=None) -> (H, W, C)``
float32 (raw, channels-last, channel 0 = positive polarity where channels are polarities);
``normalize`` maps it to [0, 1]. See docs/events.md for the time/precision design. Every entry
point passes its events through one gate, ``checks.check_events`` (EventError on bad input).
"""

from evloc_jax.events.checks import EventError, check_events, check_index_map, check_sorted
from evloc_jax.events.count import event_count
from evloc_jax.events.normalize import normalize
from evloc_jax.events.registry import REPRESENTATIONS, Representation, event_frame, get_representation
from evloc_jax.events.silc import silc
from evloc_jax.events.stream import EventStream
from evloc_jax.events.time_surface import time_surface
from evloc_jax.events.tsts import tsts, tsts_relative
from evloc_jax.events.voxel import voxel_grid
from evloc_jax.events.windows import (
    BUCKETS,
    PaddedEvents,
    bucket_size,
    pad_events,
    relative_times,
    stack_windows,
    window_bounds,
)

__all__ = [
    "BUCKETS", "EventError", "EventStream", "check_index_map", "check_sorted", "PaddedEvents",
    "REPRESENTATIONS", "Representation", "bucket_size", "check_events", "event_count", "event_frame",
    "get_representation", "normalize", "pad_events",
    "relative_times", "silc", "stack_windows", "time_surface", "tsts", "tsts_relative", "voxel_grid",
    "window_bounds",
]
