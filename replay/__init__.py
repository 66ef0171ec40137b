"""drivelog.replay"""
