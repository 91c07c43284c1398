from ._run import cli

cli()
