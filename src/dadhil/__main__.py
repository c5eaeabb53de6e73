from dadhil.cli import main

raise SystemExit(main())
