"""The wire format: every message (schema), the recording file and what a recording holds."""
