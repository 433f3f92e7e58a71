"""The ground floor: devices and processes, CPU threads, precision, atomic files, progress and
run logs.

Nothing here knows about models or data; every other part of nassd may use it.
"""
