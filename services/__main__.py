from modec_services.cli import main

raise SystemExit(main())
