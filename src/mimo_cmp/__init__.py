"""mimo_cmp: multi-zone pressure control of a CMP polishing head as a 4x4 MIMO plant."""

__version__ = "0.1.0"
