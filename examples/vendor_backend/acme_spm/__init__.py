"""ACME SPM-1 support for spmdaq: ``spmdaq.open("acme://sim?serial=ACME-42")``.

`acme_spm.sdk` stands in for the vendor's own SDK; `acme_spm.backend.AcmeBackend` adapts it
to the spmdaq `Backend` contract and is registered under the ``spmdaq.backends`` entry point
``acme`` (see pyproject.toml).
"""

__version__ = "0.1.0"
