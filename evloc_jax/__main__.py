from evloc_jax.cli import main

raise SystemExit(main())
