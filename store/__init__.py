"""drivelog.store"""
