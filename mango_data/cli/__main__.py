from mango_data.cli import main

main()
