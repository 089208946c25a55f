"""Analysis of records and images: filters, per-cycle amplitude, lock-in, Z-step
statistics, group t-tests (Tables 4.1-4.4) and image metrics (Table 4.5).

Import from the submodules: ``filters``, ``amplitude``, ``lockin``, ``steps``, ``stats``,
``images``, ``io_images``, ``record`` (one call from a record to the step result),
``tables`` (Table 4.1 data).
"""
