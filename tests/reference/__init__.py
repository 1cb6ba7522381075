"""Independent references for the tests (Mitsuba 3, closed forms); not part of the add-on."""
