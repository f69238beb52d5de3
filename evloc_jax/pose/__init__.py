"""The method's pose steps: PnP from flow, pose errors, the edge alignment, and the one pipeline
that localises a batch of event windows (``localize.localize_batch``)."""
