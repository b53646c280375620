"""``python -m vanav``: the ``vanav`` command."""

from vanav._entry import entry

entry()
