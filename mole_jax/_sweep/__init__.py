"""Parametric sweeps: many runs of one model structure as one batched, jitted computation."""

from ._dataset import (
    COLUMNS as COLUMNS,
    SUMMARY_CSV_COLUMNS as SUMMARY_CSV_COLUMNS,
    SUMMARY_UNITS as SUMMARY_UNITS,
    coordinate as coordinate,
    flat_members as flat_members,
    member_values as member_values,
    write_netcdf as write_netcdf,
    write_summary_csv as write_summary_csv,
)
from ._spec import SweepError as SweepError, SweepSpec as SweepSpec, load_sweep as load_sweep
from ._store import SweepStore as SweepStore, open_store as open_store
from ._sweep import (
    DEFAULT_CHUNK_SIZE as DEFAULT_CHUNK_SIZE,
    DEFAULT_NUM_SAVE as DEFAULT_NUM_SAVE,
    Sweep as Sweep,
    prepare as prepare,
    sweep as sweep,
)
from ._template import (
    STORE_NAME as STORE_NAME,
    StoreError as StoreError,
    dataset_bytes as dataset_bytes,
)
from ._verify import StoreCheck as StoreCheck, verify_store as verify_store
