"""Run configurations: the key registry, validation, and building models from keys."""

from .._errors import ConfigError as ConfigError
from ._assemble import (
    Members as Members,
    RunConfig as RunConfig,
    default_save_interval as default_save_interval,
)
from ._build import (
    PROFILES as PROFILES,
    Structure as Structure,
    build_model as build_model,
    soil_model_of as soil_model_of,
)
from ._keys import (
    BY_NAME as BY_NAME,
    KEYS as KEYS,
    SOLVERS as SOLVERS,
    Interval as Interval,
    Key as Key,
    fittable_keys as fittable_keys,
    sweepable_keys as sweepable_keys,
)
from ._load import (
    Values as Values,
    load_members as load_members,
    load_run as load_run,
    read_toml as read_toml,
    resolve_values as resolve_values,
    with_values as with_values,
)
from ._render import (
    configuration_markdown as configuration_markdown,
    default_config_toml as default_config_toml,
)
from ._values import MemberError as MemberError, gravity_value as gravity_value
