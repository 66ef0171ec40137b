from drivelog.cli import main

raise SystemExit(main())
