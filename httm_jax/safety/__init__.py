"""Nothing lost, nothing half-written, one line per fault. Each job has one module:

- `folders`: output folders (a reconstruction, a checkpoint): check_output_target before any work,
  atomic_dir for the write, the marker that says a folder (and which of its entries) is ours.
- `files`: the one safe-output helper for single files: check_output_file, atomic_file(s),
  write_output_file, and the signatures that say a file is ours.
- `temps`: temporary siblings, their registry, removal, the cleanup of a killed run's leftovers.
- `errors`: UnsafeOutputError (refused before any work), OutputWriteError / write_error (a write failed:
  ENOSPC, EROFS, ... in one line naming the destination).
- `signals`: install_signal_guard (SIGINT / SIGTERM / SIGHUP: temporaries removed, one line, exit 128 + n).
- `strict_json`: dumps_strict / json_safe (non-finite floats as null).

The rules, for every command: an output is written to a temporary beside the target and renamed into
place; an existing output is replaced only when it is ours and --force is given; never an input of the same
command; nothing is left on any failure or signal.
"""

from httm_jax.safety.errors import OutputWriteError, UnsafeOutputError, write_errno, write_error
from httm_jax.safety.files import (atomic_file, atomic_files, check_output_file, html_signature, is_ours,
                                   png_metadata, signed_json, write_output_file)
from httm_jax.safety.folders import (CHECKPOINT_MANIFEST, KINDS, MARKER, atomic_dir, check_output_target, foreign_entries, owner_kind,
                                     probe_writable, write_marker)
from httm_jax.safety.signals import install_orbax_noise_filter, install_signal_guard, quiet_async_logs
from httm_jax.safety.strict_json import dumps_strict, json_safe
from httm_jax.safety.temps import (OLD_TAG, TMP_TAG, TRASH_TAG, clean_stale, cleanup_live, display_path, off_stop,
                                   on_stop, remove_tree, stop_notes, temp_sibling)

__all__ = ["MARKER", "KINDS", "CHECKPOINT_MANIFEST", "UnsafeOutputError", "OutputWriteError", "owner_kind", "write_marker",
           "foreign_entries", "check_output_target", "probe_writable", "write_errno", "write_error", "display_path",
           "install_orbax_noise_filter", "temp_sibling", "clean_stale", "remove_tree", "atomic_dir", "cleanup_live",
           "install_signal_guard", "on_stop", "off_stop", "stop_notes", "quiet_async_logs", "json_safe", "dumps_strict",
           "check_output_file",
           "atomic_file", "atomic_files", "write_output_file", "is_ours", "signed_json", "html_signature",
           "png_metadata", "TMP_TAG", "OLD_TAG", "TRASH_TAG"]
