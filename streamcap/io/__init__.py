"""Input/output: the wire schema, conversions, the recording format, readers, sources and sinks."""
