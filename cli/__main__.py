from needlefuse.cli import _startup

_startup.install()  # before the heavy imports: Ctrl-C is one line and exit 130

from needlefuse.cli._app import main  # noqa: E402

main()
