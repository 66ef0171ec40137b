<?xml version="1.0" encoding="UTF-8"?>
<!--
  The jars of a single-node Apache Kafka broker, fetched from Maven Central by drivelog.ingest.broker.fetch_jars:

    mvn -q -B -f pom.xml dependency:copy-dependencies -DincludeScope=runtime -DoutputDirectory=<cache>/libs

  Nothing is built from this pom (packaging pom); it only lists what goes on the broker's classpath.
  Kafka 4.x logs through SLF4J 1.7 (slf4j-api 1.7.36 comes with kafka_2.13) and log4j2 (log4j-api/log4j-core come
  with kafka-server), so the binding is log4j-slf4j-impl (the SLF4J 1.x one), as in Kafka's own libs/ folder.
  Keep kafka.version and log4j.version in step with `mvn dependency:tree -f pom.xml`.
-->
<project xmlns="http://maven.apache.org/POM/4.0.0"
         xmlns:xsi="http://www.w3.org/2001/XMLSchema-instance"
         xsi:schemaLocation="http://maven.apache.org/POM/4.0.0 http://maven.apache.org/xsd/maven-4.0.0.xsd">
  <modelVersion>4.0.0</modelVersion>
  <groupId>dev.drivelog</groupId>
  <artifactId>drivelog-kafka-broker</artifactId>
  <version>1</version>
  <packaging>pom</packaging>

  <properties>
    <kafka.version>4.4.0</kafka.version>
    <log4j.version>2.25.5</log4j.version>
    <project.build.sourceEncoding>UTF-8</project.build.sourceEncoding>
  </properties>

  <dependencies>
    <dependency>
      <groupId>org.apache.kafka</groupId>
      <artifactId>kafka_2.13</artifactId>
      <version>${kafka.version}</version>
    </dependency>
    <dependency>
      <groupId>org.apache.logging.log4j</groupId>
      <artifactId>log4j-core</artifactId>
      <version>${log4j.version}</version>
    </dependency>
    <dependency>
      <groupId>org.apache.logging.log4j</groupId>
      <artifactId>log4j-slf4j-impl</artifactId>
      <version>${log4j.version}</version>
    </dependency>
  </dependencies>
</project>
