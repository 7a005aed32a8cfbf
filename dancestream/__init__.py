"""dancestream: multi-view dance capture as Dask/xarray/Zarr plugins."""
from __future__ import annotations

__version__ = "0.1.0"


def open(store, **kwargs):  # noqa: A001 - the public name the users asked for
    """Open a store as an ``xarray.DataTree`` with the ``.dance`` accessor registered."""
    from dancestream.query import open_store

    return open_store(store, **kwargs)
