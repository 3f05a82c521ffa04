"""The live Foxglove view service (``dlfo view``)."""
