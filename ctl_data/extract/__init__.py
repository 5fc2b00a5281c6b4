"""Extraction: bags -> ``states.parquet``, ``gridmaps.parquet``, ``samples.parquet`` and a
manifest per bag.

- :mod:`~ctl_data.extract.views`: the types every part shares (section views, a product's
  context and output, topic needs, the plan);
- :mod:`~ctl_data.extract.products`: the table of products (file, schema, config sections read,
  dependencies, how to run) everything else derives from;
- :mod:`~ctl_data.extract.plan`: the ``--stages`` selection, checked against the bag;
- :mod:`~ctl_data.extract.cache`: fingerprints, provenance hashes, cache keys, the manifest;
- :mod:`~ctl_data.extract.bag_pass`: the single time-ordered pass over a bag;
- :mod:`~ctl_data.extract.run`: :func:`extract_bag` and :func:`extract_many`;
- :mod:`~ctl_data.extract.debug_mcap`: ``--debug-mcap``, the maps as an MCAP for Foxglove.
"""

from ctl_data.extract.cache import MANIFEST, bag_fingerprint
from ctl_data.extract.plan import parse_stages, plan_stages
from ctl_data.extract.products import FILES, PRODUCTS, STAGES, Product
from ctl_data.extract.run import ExtractResult, bag_id, extract_bag, extract_many
from ctl_data.extract.views import Plan

__all__ = [
    "FILES",
    "MANIFEST",
    "PRODUCTS",
    "STAGES",
    "ExtractResult",
    "Plan",
    "Product",
    "bag_fingerprint",
    "bag_id",
    "extract_bag",
    "extract_many",
    "parse_stages",
    "plan_stages",
]
