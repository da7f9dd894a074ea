from spmdaq.cli import main

raise SystemExit(main())
