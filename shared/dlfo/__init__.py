"""dlfo: learning a wheeled robot's dynamics from LiDAR point clouds, and controlling it.

The installed package ``dlfo`` is the repository's ``shared/`` folder (common code: messages,
codec, bus, config, geometry and the numerical cores); ``dlfo_services`` is the ``services/``
folder (one thin process per service).
"""

__version__ = "0.1.0"
