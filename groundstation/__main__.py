from groundstation.cli.main import main

raise SystemExit(main())
