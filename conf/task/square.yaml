name: square
env_name: NutAssemblySquare
