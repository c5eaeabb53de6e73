from dadhil.app.cli import main

raise SystemExit(main())
