"""The results database (see :mod:`.core`)."""
from .core import *  # noqa: F401,F403
from .core import _quiet, _str_list  # noqa: F401
from .core import (CHECKSUM, DONE_STATUSES, Store, consolidate, cube, load_config_yaml, migrate,  # noqa: F401
                   note_attempt, open_store, stored_attempts)
