"""``python -m flightstack``: the same as the ``flightstack`` console script."""

from flightstack.cli import main

raise SystemExit(main())
