"""Certificates of verified controllers and their independent checker (docs/certificates.md).

``velm.certificate.write`` / ``to_json`` write a certificate (imported on use); ``velm.certificate.check``
re-proves one with its own arb arithmetic (:mod:`velm.certificate.checker`, no other velm code).
"""

from velm.certificate.checker import CheckResult, check
from velm.certificate.schema import CLAIMS, FORMAT, CertificateError

__all__ = ["check", "CheckResult", "CertificateError", "FORMAT", "CLAIMS", "write", "to_json", "to_dict",
           "summaries"]


def __getattr__(name: str):
    if name in ("write", "to_json", "to_dict", "summaries"):
        from velm.certificate import files

        return getattr(files, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
