"""The libtorch C++ runner templates (package data)."""
