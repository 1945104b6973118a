"""Pydantic models of the API, one module per resource (XCreate, XPublic, XList = {data, count})."""
