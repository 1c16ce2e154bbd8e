"""Pydantic models of lubtwin's configuration files and messages.

Every physical field carries its unit in its name or description and a bound where one
exists, so a bad file fails at load time with the field that was wrong.
"""
