from needlefuse.cli._app import main

main()
