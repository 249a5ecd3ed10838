"""`python -m ddl_jax.data.synthetic`: render one sequence (see the package docstring)."""

import sys

from ddl_jax.data.synthetic.sequence import main

sys.exit(main())
