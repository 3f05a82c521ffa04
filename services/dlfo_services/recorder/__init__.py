"""The recorder service: every ``dlfo/**`` sample into one MCAP file."""
