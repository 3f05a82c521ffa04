"""Offline registration: recorded clouds through the live scan pipeline.

:func:`register_offline` filters, de-skews and registers recorded clouds (``dlfo train`` on
recordings of raw clouds or ROS 2 bags) with the stages the live ``lidar_ingest`` and
``registration`` services build (:func:`dlfo.config.factories.scan_filter`,
:func:`~dlfo.config.factories.scan_registration`), so both give the same
``registration/pairs`` messages for the same clouds and settings.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from dlfo.config import DlfoConfig
from dlfo.config.factories import scan_filter, scan_registration
from dlfo.registration.pipeline import ScanPipeline
from dlfo.wire import messages as m


def register_offline(clouds: Iterable[m.PointCloud], cfg: DlfoConfig, *, m_corr: int | None = None
                     ) -> list[m.Correspondences]:
    """Filter, de-skew and register recorded clouds (in stamp order) as the live ingest and
    registration services do; the pairs with correspondences.

    ``m_corr``: M (default ``registration.correspondences``). The draws use
    ``numpy.random.default_rng(cfg.seed)``. An unset ``registration.params.sensor_origin_m``
    is taken from the first cloud's extrinsic.
    """
    reg = scan_registration(cfg, rng=np.random.default_rng(cfg.seed), correspondences=m_corr,
                            sensor_origin_from_config=False)
    pipeline = ScanPipeline(scan_filter(cfg), reg)
    return [m.Correspondences.from_pair(p, method=reg.method)
            for p in pipeline.pairs((c.stamp_ns, c.points, c.extrinsic, c.time_offset_s) for c in clouds)]
