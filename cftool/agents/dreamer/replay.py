"""Dreamer's sequence replay: :class:`cftool.data.replay.SequenceReplay` (one stream of rows per
sub-environment, stored episodes in extra streams, checkpointed as chunks); re-exported here."""

from cftool.data.replay import FIELDS, SequenceReplay

__all__ = ["FIELDS", "SequenceReplay"]
