"""Files in and out: recordings, frequency responses, MODEL.json, the schemas, the one atomic writer.

``readers``   tables from CSV/text, Parquet and MATLAB files (no meaning yet)
``units``     units in column headers and their factors to s, V, µm, Hz
``recording`` time recordings: :class:`~piezo_ident.io.recording.Recording`, ``load_axis_data``
``frf``       frequency-response files: :class:`~piezo_ident.io.frf.FrequencyResponse`
``modelfile`` MODEL.json: load, check, merge a section; which sample time a section has
``schema``    the shipped JSON Schemas and the one check against them
``files``     the one atomic writer (files and sets of files) and the JSON helpers
"""
