from hodata.cli import main

raise SystemExit(main())
