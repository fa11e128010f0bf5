"""Moved to :mod:`pcnormal.lab.transfer` (a helper for this project's own machines); this name
keeps importing for existing callers."""
from .lab.transfer import LOCAL_FIELDS, export_for_transfer, import_transfer, incoming_form

__all__ = ["export_for_transfer", "import_transfer", "incoming_form", "LOCAL_FIELDS"]
