"""The end-to-end product pipeline: `tdsg demo` and its report."""
