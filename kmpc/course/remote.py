"""The protocol's request and data types under the path the exercises' check files import them from
(``exercises/checks/E2.py``, ``E4.py``, ``E5.py``: ``from kmpc.course.remote import make``); the protocol
itself is :mod:`kmpc.course.rpc`."""
from .rpc import ModuleData, make

__all__ = ["ModuleData", "make"]
