# The PyPI interface wheels export their Python targets with the include directory of the
# machine that built them (/opt/python/...); point every such imported target at this
# interpreter's headers, or the generated Python extension cannot compile. Included after
# the packages' find_package calls (Python3 found first).
get_property(imported DIRECTORY PROPERTY IMPORTED_TARGETS)
foreach(target IN LISTS imported)
  get_target_property(dirs ${target} INTERFACE_INCLUDE_DIRECTORIES)
  if(dirs AND dirs MATCHES "/opt/python/")
    list(FILTER dirs EXCLUDE REGEX "^/opt/python/")
    list(APPEND dirs ${Python3_INCLUDE_DIRS})
    set_target_properties(${target} PROPERTIES INTERFACE_INCLUDE_DIRECTORIES "${dirs}")
  endif()
endforeach()
