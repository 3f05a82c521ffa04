"""The IDA-PBC controller service."""
