"""Names of a package imported from their modules on first use (PEP 562)."""

import importlib
from typing import Callable, Dict, List, Tuple


def lazy_names(package: str, homes: Dict[str, str]) -> Tuple[Callable, Callable, List[str]]:
    """
    Return ``__getattr__``, ``__dir__`` and ``__all__`` for a package's public names.

    Parameters
    ----------
    package : str
        The package's ``__name__``.
    homes : dict
        Public name -> the module (relative to ``package``) that defines it.

    """

    def __getattr__(name: str):  # noqa: N807 - the module attribute hook of PEP 562
        home = homes.get(name)
        if home is None:
            raise AttributeError(f'module {package!r} has no attribute {name!r}')
        return getattr(importlib.import_module(f'{package}.{home}'), name)

    def __dir__():  # noqa: N807
        module = importlib.import_module(package)
        return sorted(set(vars(module)) | set(homes))

    return __getattr__, __dir__, sorted(homes, key=str.lower)
