"""drivelog.ingest"""
