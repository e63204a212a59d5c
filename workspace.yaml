load_from:
  - python_module:
      module_name: r3_assets.definitions
      attribute: defs
